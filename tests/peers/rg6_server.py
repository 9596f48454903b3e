"""A Modbus TCP server (pymodbus) that emulates the OnRobot Compute Box's RG6 registers.

Loopback only. The register map is robot_io.md §2 (holding registers, unit 65 by default):
0 target force, 1 target width, 2 control (1 grip, 8 stop, 16 grip_w_offset), 258 fingertip offset,
263/264 depth, 267 actual width, 268 status bits, 275 width with offset, 1031 set fingertip offset.

Behaviour:
- a write of control 1/16 starts a move from the current width towards the target at
  `speed_mm_s`; the busy bit is set until the fingers stop; commands written while busy are ignored
  (as on the real box); control 8 stops the fingers where they are;
- an object of `object_width_mm` between the fingers stops a closing move at its width and sets
  grip detected; opening releases it;
- faults: `inject_safety_error()` (bit 6 set, commands ignored, fingers stop), `stay_busy()` (the busy
  bit never clears, commands and stop ignored — a jammed gripper), `jam_next_command()` (the next grip
  command is accepted and then jams);
- a force above 1200 or a width above 1600 (register units) is answered with ILLEGAL_VALUE, and any
  address outside the map with ILLEGAL_ADDRESS, so a driver that forgets to clamp or miscounts
  addresses fails loudly;
- `writes` logs every write request as (function code, address, values).

The datastore is a duck-typed object installed as the pymodbus server's context
(`device_ids`, `async_getValues`, `async_setValues`), the interface pymodbus >= 3.10 calls for every
request; with an older pymodbus the server refuses to start with a message saying so.

Width convention (emulator): width with offset = actual width - 2 x fingertip offset (the
fingertips sit on the inside of both aluminium fingers); control 16 targets the width with offset.
"""

from __future__ import annotations

import asyncio
import inspect
import socket
import threading
import time
from dataclasses import dataclass, field

HR_READ_WRITE = {0, 1, 2, 258}
HR_READ_ONLY = {263, 264, 267, 268, 275}
HR_WRITE_ONLY = {1031}
BUSY, GRIP, SAFETY = 1 << 0, 1 << 1, 1 << 6


@dataclass
class RG6State:
    width_mm: float = 160.0  # between the aluminium fingers
    speed_mm_s: float = 150.0
    object_width_mm: float | None = None
    fingertip_offset_mm: float = 0.0
    max_width_mm: float = 160.0
    # motion
    start_mm: float = 160.0
    target_mm: float = 160.0
    t_start: float = 0.0
    t_end: float = 0.0
    stop_mm: float = 160.0  # where the current move ends (the target, or the object's width)
    stop_is_object: bool = False
    moving: bool = False
    grip: bool = False
    # faults
    safety_error: bool = False
    stuck: bool = False
    jam_next: bool = False  # the next accepted grip command jams (busy forever, fingers frozen)
    # registers written
    force: int = 0
    width_cmd: int = 0
    control: int = 0
    commands: list[tuple[int, int, int]] = field(default_factory=list)  # (force, width, control) accepted
    ignored: int = 0


class RG6Emulator:
    """The RG6's state machine, time based and thread safe (the server thread and the test share it)."""

    def __init__(self, *, width_mm: float = 160.0, speed_mm_s: float = 150.0, object_width_mm: float | None = None,
                 fingertip_offset_mm: float = 0.0, unit: int = 65) -> None:
        self.unit = unit
        self.s = RG6State(width_mm=width_mm, speed_mm_s=speed_mm_s, object_width_mm=object_width_mm,
                          fingertip_offset_mm=fingertip_offset_mm, start_mm=width_mm, target_mm=width_mm,
                          stop_mm=width_mm)
        self.lock = threading.Lock()
        self.writes: list[tuple[int, int, list[int]]] = []
        self.reads = 0

    # --- physics ---------------------------------------------------------------------------------

    def _update(self, now: float) -> None:
        s = self.s
        if not s.moving or s.stuck:
            return
        if now >= s.t_end:
            s.width_mm, s.moving = s.stop_mm, False
            s.grip = s.stop_is_object
        else:
            f = (now - s.t_start) / max(s.t_end - s.t_start, 1e-9)
            s.width_mm = s.start_mm + (s.stop_mm - s.start_mm) * f

    def _start_move(self, target_mm: float, now: float) -> None:
        s = self.s
        s.start_mm, s.target_mm = s.width_mm, target_mm
        stop, is_obj = target_mm, False
        w_obj = s.object_width_mm
        if w_obj is not None and target_mm < s.width_mm and target_mm < w_obj <= s.width_mm + 1e-9 and s.force > 0:
            stop, is_obj = w_obj, True
        s.stop_mm, s.stop_is_object = stop, is_obj
        s.grip = False
        s.t_start = now
        s.t_end = now + abs(stop - s.width_mm) / s.speed_mm_s
        s.moving = s.t_end > now + 1e-6
        if not s.moving:
            s.width_mm, s.grip = stop, is_obj

    def _command(self, now: float) -> None:
        s = self.s
        if s.safety_error or s.stuck:
            s.ignored += 1
            return
        if s.control == 8:
            self._update(now)
            s.moving = False
            s.commands.append((s.force, s.width_cmd, s.control))
            return
        if s.control not in (1, 16):
            s.ignored += 1
            return
        if s.moving:  # new commands are ignored while busy
            s.ignored += 1
            return
        target = s.width_cmd / 10.0
        if s.control == 16:
            target += 2.0 * s.fingertip_offset_mm
        target = min(max(target, 0.0), s.max_width_mm)
        s.commands.append((s.force, s.width_cmd, s.control))
        self._start_move(target, now)
        if s.jam_next:
            s.jam_next, s.stuck = False, True

    # --- registers -------------------------------------------------------------------------------

    def _status(self) -> int:
        s = self.s
        v = 0
        if s.moving or s.stuck:
            v |= BUSY
        if s.grip:
            v |= GRIP
        if s.safety_error:
            v |= SAFETY
        return v

    def read(self, address: int, count: int) -> list[int] | str:
        """Register values, or the name of the Modbus exception to answer."""
        with self.lock:
            now = time.monotonic()
            self._update(now)
            self.reads += 1
            s = self.s
            out = []
            for a in range(address, address + count):
                if a not in HR_READ_WRITE | HR_READ_ONLY:
                    return "ILLEGAL_ADDRESS"
                off10 = int(round(s.fingertip_offset_mm * 10))
                out.append({
                    0: s.force, 1: s.width_cmd, 2: s.control,
                    258: off10 & 0xFFFF,
                    263: 0, 264: 0,
                    267: int(round(s.width_mm * 10)),
                    268: self._status(),
                    275: max(int(round((s.width_mm - 2 * s.fingertip_offset_mm) * 10)), 0),
                }[a])
            return out

    def write(self, func_code: int, address: int, values: list[int]) -> str | None:
        with self.lock:
            now = time.monotonic()
            self._update(now)
            self.writes.append((func_code, address, list(values)))
            addrs = range(address, address + len(values))
            if any(a not in HR_READ_WRITE | HR_WRITE_ONLY for a in addrs):
                return "ILLEGAL_ADDRESS"
            regs = dict(zip(addrs, values))
            if regs.get(0, 0) > 1200 or regs.get(1, 0) > 1600:
                return "ILLEGAL_VALUE"
            s = self.s
            for a, v in regs.items():
                if a == 0:
                    s.force = v
                elif a == 1:
                    s.width_cmd = v
                elif a in (258, 1031):
                    s.fingertip_offset_mm = (v - 65536 if v >= 32768 else v) / 10.0
            if 2 in regs:
                s.control = regs[2]
                self._command(now)
            return None

    # --- test controls ---------------------------------------------------------------------------

    def set_object(self, width_mm: float | None) -> None:
        with self.lock:
            self.s.object_width_mm = width_mm

    def inject_safety_error(self, on: bool = True) -> None:
        with self.lock:
            self._update(time.monotonic())
            self.s.safety_error = on
            if on:
                self.s.moving = False

    def stay_busy(self, on: bool = True) -> None:
        with self.lock:
            self._update(time.monotonic())
            self.s.stuck = on

    def jam_next_command(self) -> None:
        """The next grip command is accepted, then the fingers jam: busy stays set forever."""
        with self.lock:
            self.s.jam_next = True

    @property
    def width_mm(self) -> float:
        with self.lock:
            self._update(time.monotonic())
            return self.s.width_mm

    @property
    def commands(self) -> list[tuple[int, int, int]]:
        with self.lock:
            return list(self.s.commands)


class _Datastore:
    """What pymodbus (>= 3.10) calls as the server context; one device id (the Compute Box's)."""

    def __init__(self, emu: RG6Emulator) -> None:
        self.emu = emu

    def device_ids(self) -> list[int]:
        return [self.emu.unit]

    def _check(self, device_id: int) -> None:
        if device_id != self.emu.unit:
            from pymodbus.exceptions import NoSuchIdException

            raise NoSuchIdException(f"device_id {device_id} does not exist (the RG6 is unit {self.emu.unit})")

    async def async_getValues(self, device_id: int, func_code: int, address: int, count: int = 1):
        from pymodbus.constants import ExcCodes

        self._check(device_id)
        if func_code not in (3, 16, 6, 23):  # holding registers only
            return ExcCodes.ILLEGAL_FUNCTION
        res = self.emu.read(address, count)
        return getattr(ExcCodes, res) if isinstance(res, str) else res

    async def async_setValues(self, device_id: int, func_code: int, address: int, values):
        from pymodbus.constants import ExcCodes

        self._check(device_id)
        if func_code not in (6, 16, 23):
            return ExcCodes.ILLEGAL_FUNCTION
        res = self.emu.write(func_code, address, [int(v) for v in values])
        return getattr(ExcCodes, res) if isinstance(res, str) else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RG6Server:
    """Runs the emulator behind a pymodbus ModbusTcpServer on 127.0.0.1 in a background thread.

        with RG6Server(object_width_mm=50) as srv:
            g = RG6Gripper(cell.gripper, host=srv.host, port=srv.port)
    """

    def __init__(self, port: int = 0, *, start_timeout_s: float = 5.0, **emulator_kwargs) -> None:
        self.emulator = RG6Emulator(**emulator_kwargs)
        self.host = "127.0.0.1"
        self.port = port or free_port()
        self.start_timeout_s = start_timeout_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    def __enter__(self) -> RG6Server:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        from pymodbus.datastore import ModbusServerContext

        if "device_id" not in inspect.signature(ModbusServerContext.async_getValues).parameters:
            raise RuntimeError("tests/peers/rg6_server.py needs pymodbus >= 3.10 (the async device_id datastore API)")
        self._thread = threading.Thread(target=self._run, name=f"rg6-server:{self.port}", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            raise RuntimeError(f"the RG6 emulator did not start within {self.start_timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"the RG6 emulator failed to start: {self._error!r}") from self._error
        # the listener is up once a TCP connect succeeds
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            try:
                socket.create_connection((self.host, self.port), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the RG6 emulator is not listening on {self.host}:{self.port}") from None
                time.sleep(0.02)

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._serve())
        except BaseException as e:  # surfaced by start()
            self._error = e
            self._ready.set()
        finally:
            loop.close()

    async def _serve(self) -> None:
        import logging

        from pymodbus.datastore import ModbusDeviceContext, ModbusServerContext
        from pymodbus.server import ModbusTcpServer

        logging.getLogger("pymodbus").setLevel(logging.ERROR)  # deprecation chatter
        placeholder = ModbusServerContext(devices={self.emulator.unit: ModbusDeviceContext()}, single=False)
        server = ModbusTcpServer(placeholder, address=(self.host, self.port))
        server.context = _Datastore(self.emulator)  # every request goes through the emulator
        self._server = server
        await server.serve_forever(background=True)
        self._ready.set()
        await server.serving

    def stop(self) -> None:
        loop, server = self._loop, self._server
        if loop is not None and server is not None and not loop.is_closed():
            try:
                asyncio.run_coroutine_threadsafe(server.shutdown(), loop).result(timeout=2.0)
            except Exception:
                pass
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        self._server = self._loop = None


def main(argv: list[str] | None = None) -> int:
    """Run the emulator by hand (loopback only) until Ctrl-C, e.g. for `gondola-rt --robot ur5 --sim-cell`."""
    import argparse

    ap = argparse.ArgumentParser(description="OnRobot RG6 Compute Box Modbus emulator on 127.0.0.1")
    ap.add_argument("--port", type=int, default=5020, help="Modbus TCP port (502 needs root; default: %(default)s)")
    ap.add_argument("--unit", type=int, default=65, help="Modbus unit id (default: %(default)s)")
    ap.add_argument("--object-width-mm", type=float, default=None,
                    help="an object of this width between the fingers: a closing move stops there with grip detected")
    a = ap.parse_args(argv)
    with RG6Server(a.port, unit=a.unit, object_width_mm=a.object_width_mm) as srv:
        print(f"RG6-EMULATOR READY {srv.host}:{srv.port} unit {a.unit}", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
