"""Where to look from: the observation pose that shows the hole estimator the taught hole (for the master).

The D435 sits on the gripper 64 mm to the side of the tool axis and 78 mm above the TCP (`Cell.T_flange_optical`),
looking 15 deg back towards the axis, so the fingers and the held sample hide the disk below and behind the tool
as the camera sees it. `observation_tcp` puts the camera straight above the taught hole with the tool vertical:
then the hole, wherever within 45 mm the disk has brought it, is seen from above with the held sample's shadow
beside it. `bench_hole`'s viewpoint class ``camera_over_target`` measures it (found in every frame at 424x240 for
a camera 0.13 to 0.25 m above the disk, at 848x480 from 0.218 m: that mode sees nothing nearer than 0.195 m).
Pure geometry from the cell description: no bus, no clock, no truth. Frames: ``base``, ``tcp``; units m, rad.
"""

from __future__ import annotations

import numpy as np

from schemas.geometry import inv_T, make_T, rot_x, rot_z

# camera heights above the taught hole where bench_hole found the hole in every frame (viewpoint class
# camera_over_target, seeds 0-2, 40 scenes each) [m], per depth camera mode
FOUND_CAMERA_HEIGHT = {"424x240": (0.13, 0.25), "848x480": (0.218, 0.25)}


def observation_tcp(cell, T_base_target: np.ndarray, camera_height: float = 0.22, yaw: float = 0.0) -> np.ndarray:
    """T_base_tcp with the tool vertical (its z axis pointing down, turned by ``yaw`` [rad] about base z) whose
    camera optical centre lies ``camera_height`` [m] straight above the origin of T_base_target (the taught
    hole on the disk's top face). The default, 0.22 m, suits both modes (`FOUND_CAMERA_HEIGHT`); the TCP is then
    about 0.14 m above the disk. Raises ValueError for a non-positive height or a non-finite target."""
    T = np.asarray(T_base_target, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_base_target must be a finite 4x4 transform")
    if not camera_height > 0:
        raise ValueError(f"camera_height must be > 0, got {camera_height}")
    R = rot_z(float(yaw)) @ rot_x(np.pi) @ np.asarray(cell.T_flange_tcp, float)[:3, :3]
    T_tcp_optical = inv_T(np.asarray(cell.T_flange_tcp, float)) @ np.asarray(cell.T_flange_optical, float)
    p_cam = T[:3, 3] + np.array([0.0, 0.0, camera_height])
    return make_T(R, p_cam - R @ T_tcp_optical[:3, 3])
