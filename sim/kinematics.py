"""The pinocchio kinematic model of the cell's UR5 (the planners' and teleoperation's kinematics); its frame math is
schemas.geometry's (re-exported here).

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

import numpy as np

# the frame math lives in schemas.geometry; re-exported here for the callers of sim.kinematics
from schemas.geometry import (  # noqa: E402,F401
    R_from_quat_wxyz, T_from_pose, inv_T, log_SO3, make_T, mat_to_quat, pose_from_T, quat_to_mat, quat_wxyz_from_R,
    rot_x, rot_y, rot_z, rotation_angle, rpy_to_R,
)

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

    def __init__(self, cell):  # a built sim.cell.Cell (not imported: sim.cell builds on this module)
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
