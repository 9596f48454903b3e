"""The UR controller's modes and safety states, the driver's errors, one status snapshot."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from gondola_rt.errors import DriverError

DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT = 29999, 30004, 30003  # fixed by ur_rtde
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
SAFETY_BITS = ("normal", "reduced", "protective_stopped", "recovery", "safeguard_stopped", "system_emergency_stopped",
               "robot_emergency_stopped", "emergency_stopped", "violation", "fault", "stopped_due_to_safety")
RUNTIME_STATES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
RUNNING, POWER_OFF, IDLE = 7, 3, 5
ESTOP_MODES = {6, 7}
STOP_MODES = {3, 5, 6, 7, 8, 9, 12, 13}


class URError(DriverError):
    """Base class of the UR5 driver's errors."""


class URConnectionError(URError):
    """The controller cannot be reached or refused the connection; the message says how to fix it."""


class URTimeout(URError):
    """A ur_rtde call did not return in time (the driver is then faulted)."""


class URRecoveryError(URError):
    """`recover()` could not bring the robot back; the message says what a person must do."""


def _import_ur_rtde() -> tuple[Any, Any]:
    try:
        import rtde_control
        import rtde_receive
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("the UR5 driver needs ur_rtde: pip install ur-rtde (or gondola-rt[robot])") from e
    return rtde_control, rtde_receive


@dataclass(frozen=True)
class URStatus:
    """One reading of the robot's safety and program state (from RTDE, every cycle)."""

    connected: bool
    fresh: bool  # the RTDE state stream is advancing
    robot_mode: int
    safety_mode: int
    safety_status_bits: int
    robot_status_bits: int
    runtime_state: int
    program_running: bool
    protective_stop: bool
    emergency_stop: bool
    timestamp: float
    async_running: bool = False
    async_op_id: int = -1

    @property
    def robot_mode_name(self) -> str:
        return ROBOT_MODES.get(self.robot_mode, str(self.robot_mode))

    @property
    def safety_mode_name(self) -> str:
        return SAFETY_MODES.get(self.safety_mode, str(self.safety_mode))

    @property
    def safety_flags(self) -> tuple[str, ...]:
        return tuple(n for i, n in enumerate(SAFETY_BITS) if self.safety_status_bits >> i & 1)

    @property
    def stopped_by_safety(self) -> bool:
        return self.protective_stop or self.emergency_stop or self.safety_mode in STOP_MODES

    @property
    def ok(self) -> bool:
        """Connected, fresh, no safety stop, arm running and the control script playing."""
        return (self.connected and self.fresh and not self.stopped_by_safety and self.robot_mode == RUNNING
                and self.program_running)

    def describe(self) -> str:
        parts = []
        if not self.connected:
            parts.append("RTDE disconnected")
        elif not self.fresh:
            parts.append("RTDE state stream stale")
        parts.append(f"safety mode {self.safety_mode_name}")
        parts.append(f"safety status bits 0x{self.safety_status_bits:x} ({', '.join(self.safety_flags) or 'none'})")
        parts.append(f"robot mode {self.robot_mode_name}")
        parts.append(f"program {'running' if self.program_running else 'not running'}"
                     f" (runtime state {RUNTIME_STATES.get(self.runtime_state, self.runtime_state)})")
        return ", ".join(parts)
