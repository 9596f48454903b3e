"""The UR5 through ur_rtde (robot_io.md §1, §6); implements `Arm`.

    with UR5Arm(load_cell("d435x3")) as arm:          # host: the cell's robot.host
        ok = arm.move_to(pose_xyz_qxyzw, speed, accel)  # False, never an exception, when it did not complete
        if not ok:
            print(arm.last_error, arm.last_status.describe())

What it does, in order:

* **Connect**: a pure-Python probe of the dashboard (29999), RTDE (30004, protocol v2) and script
  (30003) ports first — ur_rtde's constructors hold the GIL and can block on a silent controller,
  so they are only called once the controller has answered; then the dashboard's remote-control
  state (PolyScope >= 5.6), robot mode and safety status; then `RTDEReceiveInterface` and
  `RTDEControlInterface` (which uploads ur_rtde's control script), and `setTcp(cell tcp_offset)`.
  A robot that is not ready (powered off, protective-stopped) connects read-only; `recover()` fixes it.
* **move_to**: the safety envelope (`SafetyEnvelope.from_cell`) checks the target, the commanded
  speed/acceleration and the step from the current TCP *before* anything is sent — a refused
  target returns False with `last_refusal` and no packet leaves the process. The key pose
  `[x y z qx qy qz qw]` becomes `[x y z rx ry rz]` (a rotation vector) and goes out as an
  asynchronous `moveL` with the cell's limits; then every cycle (8 ms) the driver kicks the
  watchdog and reads the safety mode, safety status bits, robot status, runtime state,
  `isProtectiveStopped`/`isEmergencyStopped`, the connection and the freshness of the state
  stream, until the async operation ends and the TCP is within `goal_tolerance` of the target.
* **Watchdog**: armed when the first motion is sent, i.e. when a plan starts running, and kicked
  from then on — every cycle during a move, by a keep-alive between moves — until `close()`. It is
  set to `watchdog_hz` (10 Hz) before each moveL and to `idle_watchdog_hz` (2 Hz) once the arm
  stands still, where the cameras and the planner can hold this process for longer than 0.1 s.
  If this process hangs, dies or loses the network for longer than 1/watchdog_hz during a move,
  the controller stops the program and the arm.
* **Stops**: a protective or emergency stop, a dropped connection, a stale state stream, a
  controller-side script error or a timeout make the move return False, record why in `last_error`
  and `fault` (with the safety status), and end the control script; later moves return False until
  `recover()`. Nothing recovers by itself.
* **recover()** (explicit only): emergency stop still pressed -> error saying so; protective stop ->
  wait until 5 s after it, `close safety popup`, `unlock protective stop`; power off -> `power on`,
  `brake release`; then re-upload the control script (`reuploadScript`, or reconnect after a lost
  connection), `setTcp` again and re-arm the watchdog with the next motion.
* **Ctrl-C / exceptions**: as a context manager, any exception stops the arm (`stopL`), ends the
  script (`stopScript`) and disconnects; `close()` does the same on a normal exit.
* **teach_mode()** (a context manager): free-drive for recording demonstrations by hand
  (`teachMode()`), with the watchdog armed and kicked, moves refused, and `endTeachMode()` on
  every exit (falling back to ending the control script, which ends free-drive too).
* **dry_run=True**: connects read-only (live state from `RTDEReceiveInterface`), checks every target
  exactly as above, and logs the commands it would send (`dry_run_log`) instead of moving. As
  the arm stays where it is, the step limit is checked from the last target it would have sent
  (from the live TCP for the first one), as it would be if the moves had run.

Every ur_rtde call runs on one worker thread (`RTDEControlInterface` is not thread-safe) and is
bounded by `call_timeout`: a call that does not return marks the driver faulted instead of hanging.

Parts, one job each: `status` (controller modes, errors, `URStatus`), `probe` (socket checks
without ur_rtde, for the preflight), `worker` (the one ur_rtde thread), `arm` (`UR5Arm`: the RTDE
connection and the robot state), `motion` (checked moves), `recovery` (stops, teach mode,
recovery); the dashboard client is `gondola_rt.drivers.dashboard`.
"""

from gondola_rt.drivers.ur5.arm import UR5Arm
from gondola_rt.drivers.ur5.probe import check_ur5, probe
from gondola_rt.drivers.ur5.status import (
    DASHBOARD_PORT, ESTOP_MODES, ROBOT_MODES, RTDE_PORT, RUNTIME_STATES, SAFETY_BITS, SAFETY_MODES, SCRIPT_PORT,
    STOP_MODES, URConnectionError, URError, URRecoveryError, URStatus, URTimeout,
)

__all__ = [
    "DASHBOARD_PORT", "ESTOP_MODES", "ROBOT_MODES", "RTDE_PORT", "RUNTIME_STATES", "SAFETY_BITS", "SAFETY_MODES",
    "SCRIPT_PORT", "STOP_MODES", "UR5Arm", "URConnectionError", "URError", "URRecoveryError", "URStatus", "URTimeout",
    "check_ur5", "probe",
]
