"""Frame math and the pinocchio kinematic model of the cell's UR5 (the planners' and teleoperation's kinematics).

Conventions (DESIGN.md rule 7):

* Units: m, rad, s.
* Quaternions are (w, x, y, z) everywhere in this package (MuJoCo's order, *not* pinocchio's/scipy's x, y, z, w).
* ``T_a_b`` is the 4x4 homogeneous transform that maps coordinates in frame ``b`` to frame ``a``
  (``p_a = T_a_b @ p_b``); equivalently the pose of ``b`` expressed in ``a``.
* The robot base frame ("base") is the URDF's ``base_link``: origin at the bottom of the base flange, +z up along
  the shoulder-pan axis, +x towards the arm at ``q = 0``. The MuJoCo world frame of the cell *is* this frame
  (the robot stands on the table top at the world origin), so every pose the sim reports "in the base frame" is
  also its MuJoCo world pose, and pinocchio's ``universe`` frame coincides with both.
* The flange frame is the URDF's ``tool0`` (UR controller's all-zero TCP): origin on the tool flange face,
  +z out of the flange along the tool axis.
* The TCP frame sits on the tool axis between the finger pads (see ``GripperParams.tcp_offset``), axes parallel to
  the flange's: +z along the tool, +y along the fingers' closing direction (towards the "left" finger).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    from sim.cell import Cell

# ---------------------------------------------------------------------------------------------------------------
# frame math (numpy only)
# ---------------------------------------------------------------------------------------------------------------


def rot_x(a: float) -> np.ndarray:
    """Rotation matrix about x by ``a`` [rad]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation matrix about y by ``a`` [rad]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation matrix about z by ``a`` [rad]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_R(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] to a rotation matrix: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = (float(v) for v in rpy)
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def make_T(R: np.ndarray | None = None, p=None) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation ``R`` and a translation ``p`` [m]."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = np.asarray(p, dtype=float)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (``T_b_a`` from ``T_a_b``)."""
    R = T[:3, :3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def quat_wxyz_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 from a 3x3 rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def R_from_quat_wxyz(q) -> np.ndarray:
    """3x3 rotation matrix from a quaternion (w, x, y, z) (normalized first)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def T_from_pose(pose7) -> np.ndarray:
    """4x4 transform from a pose ``(x, y, z [m], qw, qx, qy, qz)``."""
    pose7 = np.asarray(pose7, dtype=float)
    return make_T(R_from_quat_wxyz(pose7[3:7]), pose7[:3])


def pose_from_T(T: np.ndarray) -> np.ndarray:
    """Pose ``(x, y, z [m], qw, qx, qy, qz)`` from a 4x4 transform."""
    return np.concatenate([T[:3, 3], quat_wxyz_from_R(T[:3, :3])])


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle [rad] of the relative rotation ``R_a^T R_b`` (paper eq. 1), numerically safe."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def log_SO3(R: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] (axis * angle) of a rotation matrix."""
    angle = rotation_angle(np.eye(3), R)
    if angle < 1e-9:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if np.pi - angle < 1e-6:
        # axis from the symmetric part: R = 2 a a^T - I at angle pi
        a = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(a))
        a[np.arange(3) != i] *= np.sign(R[i, np.arange(3) != i] + R[np.arange(3) != i, i])
        return a / np.linalg.norm(a) * angle
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w * angle / (2.0 * np.sin(angle))


# ---------------------------------------------------------------------------------------------------------------
# pinocchio model
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IKResult:
    """Outcome of `Kinematics.ik`.

    q: joint positions [rad] (6,), within the joint position limits.
    success: position error <= ``pos_tol`` and rotation error <= ``rot_tol``.
    position_error: |p - p_target| [m]. rotation_error: angle of R^T R_target [rad]. iterations: count used.
    """

    q: np.ndarray
    success: bool
    position_error: float
    rotation_error: float
    iterations: int


class Kinematics:
    """Pinocchio model of the cell's UR5 (same URDF as the MuJoCo model) plus the fixed gripper frames.

    Frames added to the URDF model: ``"tcp"`` (``T_flange_tcp`` from ``GripperParams``) and ``"camera"`` /
    ``"camera_optical"`` (``Cell.T_flange_camera`` / ``Cell.T_flange_optical``), all rigidly on ``wrist_3_link``.
    All poses are in the robot base frame (= MuJoCo world = pinocchio universe, see the module docstring).
    """

    def __init__(self, cell: "Cell"):
        import pinocchio as pin

        self._pin = pin
        self.cell = cell
        self.model = pin.buildModelFromUrdf(str(cell.urdf_path))
        names = [self.model.names[i] for i in range(1, self.model.njoints)]
        if tuple(names) != tuple(cell.arm_joint_names):
            raise RuntimeError(f"URDF joint order {names} differs from the cell's {cell.arm_joint_names}")
        self.q_lower = np.array(cell.joint_position_lower, dtype=float)
        self.q_upper = np.array(cell.joint_position_upper, dtype=float)
        flange_id = self.model.getFrameId(cell.flange_frame_urdf)
        flange = self.model.frames[flange_id]
        parent_joint = flange.parentJoint if hasattr(flange, "parentJoint") else flange.parent
        self.flange_id = flange_id
        for name, T_flange_x in (
            ("tcp", cell.T_flange_tcp),
            ("camera", cell.T_flange_camera),
            ("camera_optical", cell.T_flange_optical),
        ):
            placement = flange.placement * pin.SE3(T_flange_x[:3, :3].copy(), T_flange_x[:3, 3].copy())
            self.model.addFrame(pin.Frame(name, parent_joint, flange_id, placement, pin.FrameType.OP_FRAME))
        self.tcp_id = self.model.getFrameId("tcp")
        self.camera_id = self.model.getFrameId("camera")
        self.optical_id = self.model.getFrameId("camera_optical")
        self.data = self.model.createData()

    def _frame_id(self, frame: str) -> int:
        ids = {"flange": self.flange_id, "tcp": self.tcp_id, "camera": self.camera_id,
               "camera_optical": self.optical_id}
        if frame not in ids:
            raise ValueError(f"unknown frame {frame!r}; expected one of {sorted(ids)}")
        return ids[frame]

    def frame_pose(self, q, frame: str = "flange") -> np.ndarray:
        """``T_base_<frame>`` (4x4) at joint positions ``q`` [rad]; frame in flange|tcp|camera|camera_optical."""
        pin = self._pin
        q = np.asarray(q, dtype=float).reshape(6)
        pin.forwardKinematics(self.model, self.data, q)
        fid = self._frame_id(frame)
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous.copy()

    def fk(self, q) -> np.ndarray:
        """``T_base_flange`` (4x4) at joint positions ``q`` [rad]."""
        return self.frame_pose(q, "flange")

    def T_base_tcp(self, q) -> np.ndarray:
        """``T_base_tcp`` (4x4) at joint positions ``q`` [rad]."""
        return self.frame_pose(q, "tcp")

    def jacobian(self, q, frame: str = "tcp", reference: str = "base") -> np.ndarray:
        """6x6 geometric Jacobian mapping qdot [rad/s] to the frame's twist (v [m/s], w [rad/s]).

        reference="base": v is the velocity of the frame origin and w the angular velocity, both in base axes.
        reference="tool": the same twist expressed in the frame's own axes.
        """
        pin = self._pin
        q = np.asarray(q, dtype=float).reshape(6)
        rf = {"base": pin.LOCAL_WORLD_ALIGNED, "tool": pin.LOCAL}[reference]
        return pin.computeFrameJacobian(self.model, self.data, q, self._frame_id(frame), rf).copy()

    def ik(
        self,
        T_target: np.ndarray,
        q0,
        frame: str = "tcp",
        max_iterations: int = 200,
        pos_tol: float = 1e-5,
        rot_tol: float = 1e-4,
        damping: float = 1e-3,
        max_step: float = 0.2,
    ) -> IKResult:
        """Damped-least-squares IK for ``T_base_<frame> = T_target`` starting at ``q0`` [rad].

        Each iteration solves ``(J^T J + damping^2 I) dq = J^T e`` with ``e = log6(T^-1 T_target)`` in the local
        frame (``damping`` dimensionless, ``max_step`` [rad] caps |dq|_inf) and clamps q to the position limits.
        Tolerances: ``pos_tol`` [m], ``rot_tol`` [rad]. The solution is the one nearest q0 that the iteration
        reaches; there is no global search.
        """
        pin = self._pin
        fid = self._frame_id(frame)
        target = pin.SE3(np.asarray(T_target[:3, :3], dtype=float).copy(), np.asarray(T_target[:3, 3], dtype=float).copy())
        q = np.clip(np.asarray(q0, dtype=float).reshape(6).copy(), self.q_lower, self.q_upper)
        it = 0
        R_t = np.asarray(T_target[:3, :3], dtype=float)
        p_t = np.asarray(T_target[:3, 3], dtype=float)
        pe, re = np.inf, np.inf
        for it in range(max_iterations + 1):
            pin.forwardKinematics(self.model, self.data, q)
            cur = pin.updateFramePlacement(self.model, self.data, fid)
            pe = float(np.linalg.norm(cur.translation - p_t))
            re = rotation_angle(cur.rotation, R_t)
            if (pe <= pos_tol and re <= rot_tol) or it == max_iterations:
                break
            err = pin.log6(cur.actInv(target)).vector
            J = pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL)
            dq = np.linalg.solve(J.T @ J + damping**2 * np.eye(6), J.T @ err)
            s = np.max(np.abs(dq))
            if s > max_step:
                dq *= max_step / s
            q = np.clip(q + dq, self.q_lower, self.q_upper)
        return IKResult(q=q, success=bool(pe <= pos_tol and re <= rot_tol), position_error=pe,
                        rotation_error=re, iterations=it)
