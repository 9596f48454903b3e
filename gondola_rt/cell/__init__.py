"""The cell as data and the geometry around it: the cell file (`cell_file`: cameras, workspace,
limits, gripper, robot), the UR5's kinematics (`kinematics`), the robot's collision shapes for the
fusion's self-filter (`robot_shapes`), eye-to-hand calibration (`calibration`) and its synthetic
ChArUco board images (`synthetic_board`), and the --cell/--cams option (`option`).
"""

from gondola_rt.cell.cell_file import (
    BUILTIN_CELLS, FORMAT, CameraSpec, Cell, CellError, GripperSpec, LinkFilter, Limits, RobotSpec, SelfFilterSpec,
    WorkspaceSpec, cell_from_dict, cell_to_dict, load_cell, resolve_cell_path, robot_dir, save_cell,
    world_from_camera_look_at,
)

__all__ = [
    "BUILTIN_CELLS", "FORMAT", "CameraSpec", "Cell", "CellError", "GripperSpec", "LinkFilter", "Limits", "RobotSpec",
    "SelfFilterSpec", "WorkspaceSpec", "cell_from_dict", "cell_to_dict", "load_cell", "resolve_cell_path", "robot_dir",
    "save_cell", "world_from_camera_look_at",
]
