"""OnRobot RG6 on the Compute Box's Modbus TCP (robot_io.md §2, option A); implements `Gripper`.

Register map (holding registers, 16-bit, unit 65):

    0 target force (1/10 N)   1 target width (1/10 mm)   2 control (1 grip, 8 stop, 16 grip_w_offset)
    258 fingertip offset (1/10 mm, signed)   267 actual width (1/10 mm, without offset)
    268 status: bit0 busy, bit1 grip detected, bit2 S1 pushed, bit3 S1 triggered, bit4 S2 pushed,
        bit5 S2 triggered, bit6 safety error   275 width with offset (1/10 mm)

A move is ONE FC16 write of ``[force, width, 16]`` at address 0, after the width and force are
clamped to the cell's RG6 range. Commands are ignored while the gripper is busy, so a move first
waits (bounded) for busy to clear, then polls busy until the fingers stop, again bounded: a gripper
that stays busy raises `RG6Fault` (after sending a stop) instead of hanging, and so does a safety
error. `close_grip()` returns whether an object is held (the grip-detected bit); `False` is a normal
outcome (nothing between the fingers), a fault is an exception, so the loop's exception path stops
the arm and closes the recording with the fault's message.

pymodbus is imported lazily; its device keyword churn (``unit=`` 2.x, ``slave=`` 3.0–3.9,
``device_id=`` ≥3.10) is resolved from the client's signature. The Compute Box serves one Modbus
client at a time, so close the gripper (or use it as a context manager) when done.
"""

from __future__ import annotations

import inspect
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from gondola_rt.errors import DriverError
from gondola_rt.cell import GripperSpec

log = logging.getLogger(__name__)

# --- the register map ----------------------------------------------------------------------------
REG_TARGET_FORCE = 0
REG_TARGET_WIDTH = 1
REG_CONTROL = 2
REG_FINGERTIP_OFFSET = 258  # 0x102
REG_ACTUAL_DEPTH = 263  # 0x107
REG_RELATIVE_DEPTH = 264  # 0x108
REG_ACTUAL_WIDTH = 267  # 0x10B
REG_STATUS = 268  # 0x10C
REG_WIDTH_WITH_OFFSET = 275  # 0x113
REG_SET_FINGERTIP_OFFSET = 1031  # 0x407

CTRL_GRIP = 1
CTRL_STOP = 8
CTRL_GRIP_W_OFFSET = 16

# the RG6's own range in register units (1/10 N, 1/10 mm); the cell's range is narrower or equal
RG6_FORCE_MAX = 1200
RG6_WIDTH_MAX = 1600

STATUS_BITS = ("busy", "grip_detected", "s1_pushed", "s1_triggered", "s2_pushed", "s2_triggered", "safety_error")


class RG6Error(DriverError):
    """The Compute Box cannot be reached or answered a Modbus request with an error.

    `what` says what happened, `fix` (may be empty) what to do; str() is both."""

    def __init__(self, what: str, fix: str = "") -> None:
        super().__init__(f"{what}. {fix}" if fix else what)
        self.what, self.fix = what, fix


class RG6Fault(RG6Error):
    """The gripper did not do what it was told: it stayed busy, or reports a safety error."""


@dataclass(frozen=True)
class RG6Status:
    """The status register (268) decoded."""

    raw: int
    busy: bool
    grip_detected: bool
    s1_pushed: bool
    s1_triggered: bool
    s2_pushed: bool
    s2_triggered: bool
    safety_error: bool

    @classmethod
    def from_register(cls, value: int) -> RG6Status:
        v = int(value) & 0xFFFF
        return cls(v, *(bool(v >> i & 1) for i in range(len(STATUS_BITS))))

    @property
    def safety_ok(self) -> bool:
        """No safety error and neither safety switch triggered."""
        return not (self.safety_error or self.s1_triggered or self.s2_triggered)

    def describe(self) -> str:
        on = [n for n in STATUS_BITS if getattr(self, n)]
        return f"status 0x{self.raw:04x} ({', '.join(on) if on else 'idle'})"


@dataclass(frozen=True)
class GripResult:
    """What one move ended in. `width` metres (with fingertip offset), as read back."""

    ok: bool
    width: float
    grip_detected: bool
    status: RG6Status
    elapsed_s: float
    message: str


def _modbus_client_class() -> type:
    try:
        from pymodbus.client import ModbusTcpClient  # pymodbus >= 3
    except ImportError:
        try:
            from pymodbus.client.sync import ModbusTcpClient  # type: ignore[no-redef]  # pymodbus 2.x
        except ImportError as e:
            raise RG6Error(
                "the RG6 driver needs pymodbus, which is not installed",
                "pip install 'pymodbus>=3.6' (or the robot extra: pip install 'gondola-rt[robot]')",
            ) from e
    return ModbusTcpClient


def _device_keyword(method: Callable[..., Any]) -> str:
    """'device_id' (pymodbus >= 3.10), 'slave' (3.0-3.9) or 'unit' (2.x)."""
    try:
        params = inspect.signature(method).parameters
    except (TypeError, ValueError):
        return "device_id"
    for name in ("device_id", "slave", "unit"):
        if name in params:
            return name
    return "device_id"


class RG6Gripper:
    """The RG6 through the Compute Box (`Gripper`). Widths in metres, forces in newtons.

    `spec` is the cell's gripper (`cell.gripper`): host, port, unit and the width/force ranges every
    command is clamped to. `host`/`port`/`unit` override it (e.g. 127.0.0.1 for the emulator).
    `timeout_s` bounds each Modbus request; `busy_timeout_s` bounds a move (default: twice a full
    stroke at `spec.speed` plus 1 s, at least 5 s); `poll_s` is the busy-poll period. `start_window_s` is how long
    after a command the driver waits for busy to rise before it takes a still-idle gripper as done
    (a move shorter than one poll, or a grip on an object already held). `raise_on_fault=False`
    makes `open()`/`close_grip()` return False on a fault instead of raising (`last_error` says why).
    `client_factory(host, port, timeout_s)` replaces the pymodbus client (tests).
    `dry_run=True` reads the live state but logs each move's register write (`dry_run_log`)
    instead of sending it (no write leaves the process; `open()`/`close_grip()` report the
    gripper as it is).
    """

    def __init__(
        self,
        spec: GripperSpec,
        *,
        host: str | None = None,
        port: int | None = None,
        unit: int | None = None,
        timeout_s: float = 1.0,
        busy_timeout_s: float | None = None,
        poll_s: float = 0.02,
        start_window_s: float = 0.1,
        force: float | None = None,
        raise_on_fault: bool = True,
        connect: bool = True,
        client_factory: Callable[[str, int, float], Any] | None = None,
        dry_run: bool = False,
    ) -> None:
        if timeout_s <= 0 or poll_s <= 0 or start_window_s < 0:
            raise ValueError("timeout_s and poll_s must be > 0, start_window_s >= 0")
        self.spec = spec
        self.host = host or spec.host
        self.port = int(port if port is not None else spec.port)
        self.unit = int(unit if unit is not None else spec.unit)
        self.timeout_s = float(timeout_s)
        stroke_s = (spec.width_max - spec.width_min) / max(spec.speed, 1e-3)
        # default: generous (the real RG6's speed depends on the force); a jam is still caught in seconds
        self.busy_timeout_s = float(busy_timeout_s if busy_timeout_s is not None else max(5.0, 2.0 * stroke_s + 1.0))
        if self.busy_timeout_s <= 0:
            raise ValueError(f"busy_timeout_s must be > 0 (got {busy_timeout_s})")
        self.poll_s = float(poll_s)
        self.start_window_s = float(start_window_s)
        self.force = spec.clamp_force(spec.default_force if force is None else force)
        self.raise_on_fault = raise_on_fault
        self.last_error: str | None = None
        self.last_result: GripResult | None = None
        self.writes = 0  # Modbus write requests sent (a move is exactly one)
        self.dry_run = bool(dry_run)
        self.dry_run_log: list[str] = []
        self._client_factory = client_factory
        self._client: Any = None
        self._kw = "device_id"
        self._lock = threading.RLock()  # the pymodbus sync client is not thread safe
        if connect:
            self.connect()

    # --- connection ------------------------------------------------------------------------------

    @property
    def where(self) -> str:
        return f"RG6 Compute Box {self.host}:{self.port} (unit {self.unit})"

    def connect(self) -> None:
        """Open the Modbus TCP connection; RG6Error (with the fix) when it cannot."""
        with self._lock:
            self._connect()

    def _connect(self) -> None:
        if self._client is not None:
            return
        if self._client_factory is not None:
            client = self._client_factory(self.host, self.port, self.timeout_s)
        else:
            cls = _modbus_client_class()
            kwargs: dict[str, Any] = {"port": self.port, "timeout": self.timeout_s}
            try:
                params = inspect.signature(cls.__init__).parameters
            except (TypeError, ValueError):
                params = {}
            if "retries" in params:
                kwargs["retries"] = 1
            if "reconnect_delay" in params:
                kwargs["reconnect_delay"] = 0.1
                kwargs["reconnect_delay_max"] = 1.0
            client = cls(self.host, **kwargs)
        try:
            ok = client.connect()
        except Exception as e:  # pymodbus raises or returns False depending on the version
            ok, why = False, f"{type(e).__name__}: {e}"
        else:
            why = "no answer"
        if not ok:
            why = self._probe() or why
            try:
                client.close()
            except Exception:
                pass
            raise RG6Error(
                f"cannot connect to the {self.where}: {why}",
                "check the Compute Box is powered and on the network (default 192.168.1.1:502), that "
                "gripper.host/port in the cell file match it, and that no other Modbus client (a second "
                "gondola-rt, a PLC) holds its single connection",
            )
        self._client = client
        self._kw = _device_keyword(client.read_holding_registers)

    def _probe(self) -> str | None:
        """Why a TCP connect fails (refused, timed out, no route), asked only after the client failed."""
        import socket

        try:
            socket.create_connection((self.host, self.port), timeout=self.timeout_s).close()
        except socket.timeout:
            return f"no answer within {self.timeout_s:g} s"
        except OSError as e:
            return (e.strerror or str(e)).lower()
        return None

    def close(self) -> None:
        """Close the connection (the gripper keeps its position)."""
        with self._lock:
            client, self._client = self._client, None
        if client is not None:
            try:
                client.close()
            except Exception:
                log.exception("closing the Modbus client failed")

    def __enter__(self) -> RG6Gripper:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- raw register access ---------------------------------------------------------------------

    def _require(self) -> Any:
        if self._client is None:
            self._connect()
        return self._client

    def read_registers(self, address: int, count: int = 1) -> list[int]:
        with self._lock:
            return self._read(address, count)

    def _read(self, address: int, count: int) -> list[int]:
        client = self._require()
        try:
            rr = client.read_holding_registers(address, count=count, **{self._kw: self.unit})
        except Exception as e:
            raise RG6Error(f"{self.where}: reading register {address} failed: {type(e).__name__}: {e}") from e
        if rr is None or (hasattr(rr, "isError") and rr.isError()):
            raise RG6Error(f"{self.where}: reading register {address} (x{count}) answered {rr}")
        regs = list(rr.registers)[:count]
        if len(regs) != count:
            raise RG6Error(f"{self.where}: reading register {address} returned {len(regs)} of {count} values")
        return regs

    def write_registers(self, address: int, values: list[int]) -> None:
        """One FC16 write (write multiple registers)."""
        with self._lock:
            self._write(address, values)

    def _write(self, address: int, values: list[int]) -> None:
        client = self._require()
        self.writes += 1
        try:
            rr = client.write_registers(address, list(values), **{self._kw: self.unit})
        except Exception as e:
            raise RG6Error(f"{self.where}: writing {values} at register {address} failed: {type(e).__name__}: {e}") from e
        if rr is None or (hasattr(rr, "isError") and rr.isError()):
            raise RG6Error(f"{self.where}: writing {values} at register {address} answered {rr}")

    # --- state -----------------------------------------------------------------------------------

    def status(self) -> RG6Status:
        return RG6Status.from_register(self.read_registers(REG_STATUS)[0])

    def width(self) -> float:
        """Measured width (metres) between the fingertips (with the fingertip offset)."""
        return self.read_registers(REG_WIDTH_WITH_OFFSET)[0] / 10000.0

    def raw_width(self) -> float:
        """Measured width (metres) between the aluminium fingers (without the offset)."""
        return self.read_registers(REG_ACTUAL_WIDTH)[0] / 10000.0

    def fingertip_offset(self) -> float:
        """The configured fingertip offset (metres, signed)."""
        v = self.read_registers(REG_FINGERTIP_OFFSET)[0]
        return (v - 65536 if v >= 32768 else v) / 10000.0

    def holding(self) -> bool:
        return self.status().grip_detected

    # --- commands --------------------------------------------------------------------------------

    def command_registers(self, width: float, force: float | None = None) -> list[int]:
        """The clamped ``[force 1/10 N, width 1/10 mm, 16]`` a move writes at address 0."""
        w = self.spec.clamp_width(float(width))
        f = self.spec.clamp_force(self.force if force is None else float(force))
        return [
            min(max(int(round(f * 10.0)), 0), RG6_FORCE_MAX),
            min(max(int(round(w * 10000.0)), 0), RG6_WIDTH_MAX),
            CTRL_GRIP_W_OFFSET,
        ]

    def stop(self) -> None:
        """Stop the fingers where they are (control = 8)."""
        if self.dry_run:
            self.dry_run_log.append(f"write_registers({REG_CONTROL}, [{CTRL_STOP}])  # stop")
            return
        self.write_registers(REG_CONTROL, [CTRL_STOP])

    def move(self, width: float, force: float | None = None) -> GripResult:
        """Move the fingers to `width` (m) with `force` (N), both clamped; wait until they stop.

        Raises RG6Fault when the gripper reports a safety error or is still busy after
        `busy_timeout_s` (a stop is sent first); RG6Error when the Compute Box does not answer.
        """
        regs = self.command_registers(width, force)
        t0 = time.monotonic()
        st = self.status()
        if self.dry_run:
            text = f"write_registers({REG_TARGET_FORCE}, {regs})  # {regs[1] / 10:.1f} mm at {regs[0] / 10:.1f} N"
            self.dry_run_log.append(text)
            log.info("RG6 dry run: would send %s", text)
            w = self.width()
            res = GripResult(ok=True, width=w, grip_detected=st.grip_detected, status=st, elapsed_s=0.0,
                             message=f"dry run: width {w * 1000:.1f} mm (would command {regs[1] / 10:.1f} mm)")
            self.last_result, self.last_error = res, None
            return res
        if st.busy:  # a command sent now would be ignored: wait for the previous move to end
            st = self._wait(lambda s: not s.busy, t0 + self.busy_timeout_s)
            if st.busy:
                self._fault_busy(st, time.monotonic() - t0, "before the command (the previous move never ended)")
        if st.safety_error:
            self._fault_safety(st)
        self.write_registers(REG_TARGET_FORCE, regs)  # ONE write: force, width, control
        t_cmd = time.monotonic()
        # busy may rise a poll later than the write; a move shorter than that never shows it
        st = self._wait(lambda s: s.busy or s.safety_error, t_cmd + self.start_window_s)
        if st.busy:
            st = self._wait(lambda s: not s.busy or s.safety_error, t_cmd + self.busy_timeout_s)
        if st.safety_error:
            self._fault_safety(st)
        if st.busy:
            self._fault_busy(st, time.monotonic() - t_cmd, f"after commanding {regs[1] / 10:.1f} mm")
        w = self.width()
        res = GripResult(
            ok=True, width=w, grip_detected=st.grip_detected, status=st, elapsed_s=time.monotonic() - t0,
            message=f"width {w * 1000:.1f} mm (commanded {regs[1] / 10:.1f} mm at {regs[0] / 10:.1f} N), "
                    f"{'grip detected' if st.grip_detected else 'no grip'}",
        )
        self.last_result, self.last_error = res, None
        log.debug("RG6 %s", res.message)
        return res

    def _wait(self, done: Callable[[RG6Status], bool], deadline: float) -> RG6Status:
        """Poll the status until `done` or the deadline; returns the last status read."""
        while True:
            st = self.status()
            if done(st) or time.monotonic() >= deadline:
                return st
            time.sleep(min(self.poll_s, max(0.0, deadline - time.monotonic())))

    def _fault_busy(self, st: RG6Status, waited: float, when: str) -> None:
        try:
            self.stop()
        except RG6Error:
            log.exception("sending stop to a busy RG6 failed")
        raise RG6Fault(
            f"{self.where}: gripper still busy {waited:.2f} s {when} ({st.describe()}); sent stop. Check "
            f"nothing blocks the fingers and the tool cable, then power-cycle the Compute Box if it persists"
        )

    def _fault_safety(self, st: RG6Status) -> None:
        raise RG6Fault(
            f"{self.where}: gripper reports a safety error ({st.describe()}); commands are ignored until it is "
            f"cleared: free the fingers, check the tool cable, then power-cycle the Compute Box"
        )

    def _guarded(self, width: float, force: float | None) -> GripResult | None:
        try:
            return self.move(width, force)
        except RG6Fault as e:
            self.last_error = str(e)
            log.error("%s", e)
            if self.raise_on_fault:
                raise
            return None

    def open(self) -> bool:
        """Open fully (the cell's width_max); True when the move ended without a fault."""
        return self._guarded(self.spec.width_max, None) is not None

    def close_grip(self, force: float | None = None) -> bool:
        """Close with the configured force; True when an object is held (grip detected)."""
        res = self._guarded(self.spec.width_min, force)
        return bool(res is not None and res.grip_detected)
