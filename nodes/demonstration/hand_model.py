"""The human arm-hand model: one pinocchio model built in code, shared by the glove emulator and the fusion IK.

Frames (right arm, quaternions w, x, y, z, SI units):

* ``liberty_tx`` -- the Liberty transmitter frame, pinocchio's universe of the full model: +z up, +x forward from
  the operator, +y to the operator's left. The Cobra's inertial frame is aligned with it at calibration (heading
  reset), so IMU orientations are expressed in the same axes.
* ``shoulder`` -- fixed at ``ArmHandGeometry.T_tx_shoulder``. At q = 0 the arm points forward (+x), palm down.
* ``hand`` -- the back of the hand at the wrist joint centre: +x towards the fingers, +z dorsal (up, palm down),
  +y towards the thumb. The Cobra hand IMU is aligned with it; the Liberty wrist sensor sits at
  ``T_hand_wrist_sensor`` on the back of the hand.
* ``<finger>_tip`` -- the Liberty micro-sensor on the nail of each distal phalanx (axes parallel to the phalanx).

Joints (27, all revolute, rad): shoulder yaw/pitch/roll, elbow flexion, forearm pronation, wrist flexion/deviation,
then per finger (thumb, index, middle, ring, little) four joints: MCP (thumb: CMC) abduction and flexion, PIP
(thumb: MCP) and DIP (thumb: IP) flexion; flexion is positive towards the palm. Limits are anatomical ranges of
motion (active ROM of adults, rounded).

`ArmHandModel.hand` is the hand alone (its universe is the ``hand`` frame, its 20 joints the fingers'), built by
the very same code as the hand subtree of the full model, so that the fusion solves each finger in hand
coordinates without the arm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

FINGERS = ("thumb", "index", "middle", "ring", "little")
ARM_JOINTS = ("shoulder_yaw", "shoulder_pitch", "shoulder_roll", "elbow_flex", "forearm_pronation", "wrist_flex",
              "wrist_dev")
# (name suffixes of the four finger joints, thumb first)
_FINGER_JOINT_SUFFIX = {"thumb": ("cmc_abd", "cmc_flex", "mcp", "ip")}
_FINGER_JOINT_SUFFIX.update({f: ("mcp_abd", "mcp_flex", "pip", "dip") for f in FINGERS[1:]})
# the Cobra's 16 hand IMUs (hand back + three phalanges per finger) plus forearm and upper arm, in message order
IMU_SEGMENTS = ("upper_arm", "forearm", "hand") + tuple(f"{f}_{i}" for f in FINGERS for i in (1, 2, 3))
LIBERTY_SENSORS = ("wrist",) + tuple(f"{f}_tip" for f in FINGERS)


def _rz(a):
    return Rotation.from_rotvec([0.0, 0.0, a]).as_matrix()


def _rx(a):
    return Rotation.from_rotvec([a, 0.0, 0.0]).as_matrix()


@dataclass(frozen=True)
class FingerGeometry:
    """One finger: MCP (thumb CMC) position in the hand frame [m], base rotation (rotation vector, rad) of its first
    joint frame, phalanx lengths [m], joint limits [rad] (abduction, flexion, PIP/MCP, DIP/IP)."""

    base: tuple[float, float, float]
    base_rotvec: tuple[float, float, float]
    lengths: tuple[float, float, float]
    lower: tuple[float, float, float, float]
    upper: tuple[float, float, float, float]


def _default_fingers() -> tuple:
    thumb_rot = tuple(Rotation.from_matrix(_rz(0.6) @ _rx(-1.2)).as_rotvec())
    return (
        FingerGeometry((0.025, 0.020, -0.015), thumb_rot, (0.045, 0.032, 0.027),
                                (-0.40, -0.30, -0.20, -0.30), (0.80, 0.90, 1.00, 1.40)),
        FingerGeometry((0.085, 0.022, 0.0), (0, 0, 0), (0.046, 0.027, 0.020),
                                (-0.35, -0.35, 0.0, -0.10), (0.35, 1.57, 1.90, 1.40)),
        FingerGeometry((0.088, 0.002, 0.0), (0, 0, 0), (0.050, 0.031, 0.021),
                                 (-0.25, -0.35, 0.0, -0.10), (0.25, 1.57, 1.90, 1.40)),
        FingerGeometry((0.082, -0.017, 0.0), (0, 0, 0), (0.047, 0.029, 0.021),
                               (-0.30, -0.35, 0.0, -0.10), (0.30, 1.57, 1.90, 1.40)),
        FingerGeometry((0.074, -0.034, 0.0), (0, 0, 0), (0.037, 0.022, 0.019),
                                 (-0.40, -0.35, 0.0, -0.10), (0.40, 1.57, 1.90, 1.40)),
    )


@dataclass(frozen=True)
class ArmHandGeometry:
    """Segment lengths [m], joint limits [rad] and sensor mounts of the arm-hand model.

    T_tx_shoulder: shoulder position [m] in the transmitter frame (the operator stands behind the transmitter).
    upper_arm, forearm: segment lengths [m]. arm_lower / arm_upper: limits of the seven arm joints [rad].
    wrist_sensor: Liberty wrist sensor position on the back of the hand, in the hand frame [m].
    fingers: the five `FingerGeometry` in `FINGERS` order.
    nail_offset: fingertip micro-sensor position in the distal phalanx frame, from the phalanx end [m]
        (back along the phalanx, up on the nail).
    """

    T_tx_shoulder: tuple[float, float, float] = (-0.35, -0.20, 0.25)
    upper_arm: float = 0.30
    forearm: float = 0.26
    arm_lower: tuple[float, ...] = (-1.50, -1.60, -1.20, 0.00, -1.30, -1.20, -0.50)
    arm_upper: tuple[float, ...] = (1.60, 1.40, 1.20, 2.50, 1.30, 1.20, 0.35)
    wrist_sensor: tuple[float, float, float] = (0.040, 0.0, 0.015)
    nail_offset: tuple[float, float] = (-0.006, 0.006)
    fingers: tuple = field(default_factory=_default_fingers)

    def finger(self, name: str) -> FingerGeometry:
        """Geometry of finger ``name`` (one of `FINGERS`)."""
        return self.fingers[FINGERS.index(name)]


def _revolute(axis: str | np.ndarray):
    if isinstance(axis, str):
        return {"x": pin.JointModelRX(), "y": pin.JointModelRY(), "z": pin.JointModelRZ()}[axis]
    return pin.JointModelRevoluteUnaligned(np.asarray(axis, float))


def _add_joint(model, parent, name, axis, placement, lo, hi):
    jid = model.addJoint(parent, _revolute(axis), placement, name, np.array([100.0]), np.array([10.0]),
                         np.array([lo]), np.array([hi]))
    model.appendBodyToJoint(jid, pin.Inertia.FromSphere(0.05, 0.01), pin.SE3.Identity())
    return jid


def _add_frame(model, name, joint, placement=None):
    placement = pin.SE3.Identity() if placement is None else placement
    return model.addFrame(pin.Frame(name, joint, 0, placement, pin.FrameType.OP_FRAME))


def _add_hand(model, parent: int, placement: pin.SE3, geo: ArmHandGeometry) -> None:
    """The hand subtree (fingers, IMU and sensor frames) on joint ``parent`` at ``placement``: one code for the
    full model and the hand-only model."""
    _add_frame(model, "hand", parent, placement)
    _add_frame(model, "imu_hand", parent, placement)
    _add_frame(model, "wrist_sensor", parent, placement * pin.SE3(np.eye(3), np.array(geo.wrist_sensor)))
    for f in FINGERS:
        fg = geo.finger(f)
        sfx = _FINGER_JOINT_SUFFIX[f]
        base = placement * pin.SE3(Rotation.from_rotvec(fg.base_rotvec).as_matrix(), np.array(fg.base))
        j = _add_joint(model, parent, f"{f}_{sfx[0]}", "z", base, fg.lower[0], fg.upper[0])
        j = _add_joint(model, j, f"{f}_{sfx[1]}", "y", pin.SE3.Identity(), fg.lower[1], fg.upper[1])
        _add_frame(model, f"imu_{f}_1", j)
        j = _add_joint(model, j, f"{f}_{sfx[2]}", "y", pin.SE3(np.eye(3), np.array([fg.lengths[0], 0, 0])),
                       fg.lower[2], fg.upper[2])
        _add_frame(model, f"imu_{f}_2", j)
        j = _add_joint(model, j, f"{f}_{sfx[3]}", "y", pin.SE3(np.eye(3), np.array([fg.lengths[1], 0, 0])),
                       fg.lower[3], fg.upper[3])
        _add_frame(model, f"imu_{f}_3", j)
        tip = np.array([fg.lengths[2] + geo.nail_offset[0], 0.0, geo.nail_offset[1]])
        _add_frame(model, f"{f}_tip", j, pin.SE3(np.eye(3), tip))


def build_models(geo: ArmHandGeometry) -> tuple[pin.Model, pin.Model]:
    """(full arm-hand model in the transmitter frame, hand-only model in the hand frame)."""
    full = pin.Model()
    full.name = "arm_hand"
    sh = pin.SE3(np.eye(3), np.array(geo.T_tx_shoulder, float))
    lo, hi = geo.arm_lower, geo.arm_upper
    j = _add_joint(full, 0, "shoulder_yaw", "z", sh, lo[0], hi[0])
    j = _add_joint(full, j, "shoulder_pitch", "y", pin.SE3.Identity(), lo[1], hi[1])
    j = _add_joint(full, j, "shoulder_roll", "x", pin.SE3.Identity(), lo[2], hi[2])
    _add_frame(full, "imu_upper_arm", j)
    # elbow flexion raises the forearm (rotation about -y), then pronation about the forearm axis
    j = _add_joint(full, j, "elbow_flex", np.array([0.0, -1.0, 0.0]),
                   pin.SE3(np.eye(3), np.array([geo.upper_arm, 0, 0])), lo[3], hi[3])
    j = _add_joint(full, j, "forearm_pronation", "x", pin.SE3.Identity(), lo[4], hi[4])
    _add_frame(full, "imu_forearm", j)
    j = _add_joint(full, j, "wrist_flex", "y", pin.SE3(np.eye(3), np.array([geo.forearm, 0, 0])), lo[5], hi[5])
    j = _add_joint(full, j, "wrist_dev", "z", pin.SE3.Identity(), lo[6], hi[6])
    _add_hand(full, j, pin.SE3.Identity(), geo)
    hand = pin.Model()
    hand.name = "hand"
    _add_hand(hand, 0, pin.SE3.Identity(), geo)
    return full, hand


class ArmHandModel:
    """The shared arm-hand model: ``model`` (27 joints, universe = ``liberty_tx``) and ``hand`` (the 20 finger
    joints, universe = ``hand``), their data, names, limits and frame ids, and the conversions both the emulator
    and the fusion need (segment orientations <-> joint angles)."""

    def __init__(self, geometry: ArmHandGeometry | None = None):
        self.geometry = geometry or ArmHandGeometry()
        self.model, self.hand = build_models(self.geometry)
        self.data, self.hand_data = self.model.createData(), self.hand.createData()
        self.joint_names = tuple(self.model.names[i] for i in range(1, self.model.njoints))
        self.finger_joint_names = tuple(self.hand.names[i] for i in range(1, self.hand.njoints))
        assert self.model.nq == 27 and self.hand.nq == 20
        assert self.joint_names[7:] == self.finger_joint_names
        self.lower, self.upper = self.model.lowerPositionLimit.copy(), self.model.upperPositionLimit.copy()
        self.hand_lower, self.hand_upper = self.lower[7:].copy(), self.upper[7:].copy()
        self.finger_slices = tuple(slice(4 * i, 4 * i + 4) for i in range(5))  # into the 20 finger joints
        self.tip_ids = np.array([self.model.getFrameId(f"{f}_tip") for f in FINGERS])
        self.hand_tip_ids = np.array([self.hand.getFrameId(f"{f}_tip") for f in FINGERS])
        self.imu_ids = np.array([self.model.getFrameId(f"imu_{s}") for s in IMU_SEGMENTS])
        self.hand_id = self.model.getFrameId("hand")
        self.wrist_sensor_id = self.model.getFrameId("wrist_sensor")
        ws = np.eye(4)
        ws[:3, 3] = self.geometry.wrist_sensor
        self.T_hand_wrist_sensor = ws
        # fixed base rotation of each finger's first joint (hand frame), for the IMU joint extraction
        self._R_base = np.array([Rotation.from_rotvec(self.geometry.finger(f).base_rotvec).as_matrix()
                                 for f in FINGERS])

    # ------------------------------------------------------------------ forward kinematics
    def forward(self, q) -> None:
        """Full-model forward kinematics and frame placements at ``q`` (27,) [rad]."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))

    def frame_T(self, fid: int) -> np.ndarray:
        """4x4 pose of frame ``fid`` in the transmitter frame after `forward`."""
        return self.data.oMf[int(fid)].homogeneous

    def segment_rotations(self, q) -> np.ndarray:
        """(18, 3, 3) orientations of the IMU segments (`IMU_SEGMENTS` order) in the transmitter frame."""
        self.forward(q)
        return np.array([self.data.oMf[int(i)].rotation for i in self.imu_ids])

    def sensor_poses(self, q) -> np.ndarray:
        """(6, 4, 4) true poses of the Liberty sensors (`LIBERTY_SENSORS` order: wrist, five tips), transmitter
        frame; `forward` is run first."""
        self.forward(q)
        ids = (self.wrist_sensor_id,) + tuple(self.tip_ids)
        return np.array([self.data.oMf[int(i)].homogeneous for i in ids])

    def hand_tips(self, q_fingers) -> np.ndarray:
        """(5, 4, 4) fingertip sensor poses in the hand frame for the 20 finger joints ``q_fingers`` [rad]."""
        pin.framesForwardKinematics(self.hand, self.hand_data, np.asarray(q_fingers, float))
        return np.array([self.hand_data.oMf[int(i)].homogeneous for i in self.hand_tip_ids])

    # ------------------------------------------------------------------ IMU orientations -> joint angles
    def joints_from_segments(self, R: np.ndarray) -> np.ndarray:
        """Joint angles (27,) [rad] from the 18 segment orientations ``R`` (18, 3, 3) (transmitter axes): each joint
        group is read off the relative rotation of its two segments (shoulder: from the transmitter axes, as the Cobra
        set has no torso IMU, a turned torso shows in the shoulder angles), clipped to the joint limits. Noise or drift in the orientations shows up as joint
        errors, exactly as in the real glove's skeleton."""
        R = np.asarray(R, float)
        ua, fa, hd = R[0], R[1], R[2]
        ph = R[3:].reshape(5, 3, 3, 3)  # finger, phalanx, 3x3
        q = np.empty(27)
        q[0:3] = euler_zyx(ua)
        e = euler_yxz(ua.T @ fa)  # ua^T fa = R_y(-e) R_x(p)
        q[3], q[4] = -e[0], e[1]
        w = euler_yzx(fa.T @ hd)
        q[5], q[6] = w[0], w[1]
        # MCP/CMC: hand^T p1 = R_base Rz(abd) Ry(flex)
        rel = self._R_base.transpose(0, 2, 1) @ hd.T @ ph[:, 0]  # R_base^T hand^T p1
        mcp = euler_zyx(rel)
        # PIP / DIP: p_k^T p_{k+1} = Ry(angle)
        r12 = np.einsum("fji,fjk->fik", ph[:, 0], ph[:, 1])
        r23 = np.einsum("fji,fjk->fik", ph[:, 1], ph[:, 2])
        qf = np.stack([mcp[:, 0], mcp[:, 1], np.arctan2(r12[:, 0, 2], r12[:, 0, 0]),
                       np.arctan2(r23[:, 0, 2], r23[:, 0, 0])], axis=1)
        q[7:] = qf.reshape(-1)
        return np.clip(q, self.lower, self.upper)

    # ------------------------------------------------------------------ arm IK (the emulator's operator)
    def arm_ik(self, T_tx_hand: np.ndarray, q0: np.ndarray, iterations: int = 3, damping: float = 0.02) -> np.ndarray:
        """The seven arm joints that put the ``hand`` frame at ``T_tx_hand`` (4x4), damped least squares from ``q0``
        (27,) (its finger joints are kept), ``iterations`` steps, clipped to the limits; returns the new q (27,)."""
        q = np.array(q0, float)
        target = pin.SE3(T_tx_hand[:3, :3].copy(), T_tx_hand[:3, 3].copy())
        model, data, fid = self.model, self.data, int(self.hand_id)
        d2 = damping**2 * np.eye(6)
        lo, hi = self.lower[:7], self.upper[:7]
        for _ in range(iterations):
            pin.computeJointJacobians(model, data, q)
            cur = pin.updateFramePlacement(model, data, fid)  # the hand frame only (what the Jacobian needs)
            err = pin.log6(cur.actInv(target)).vector
            J = pin.getFrameJacobian(model, data, fid, pin.LOCAL)[:, :7]
            dq = J.T @ np.linalg.solve(J @ J.T + d2, err)
            q[:7] = np.clip(q[:7] + dq, lo, hi)
        return q


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """Intrinsic Z-Y-X angles (..., 3) [rad] of R = Rz(a) Ry(b) Rx(c), (..., 3, 3) (scipy's ``as_euler("ZYX")``
    away from gimbal lock, in closed form)."""
    R = np.asarray(R, float)
    return np.stack([np.arctan2(R[..., 1, 0], R[..., 0, 0]),
                     np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0])),
                     np.arctan2(R[..., 2, 1], R[..., 2, 2])], -1)


def euler_yxz(R: np.ndarray) -> np.ndarray:
    """Intrinsic Y-X-Z angles (..., 3) [rad] of R = Ry(a) Rx(b) Rz(c) (scipy's ``as_euler("YXZ")``)."""
    R = np.asarray(R, float)
    return np.stack([np.arctan2(R[..., 0, 2], R[..., 2, 2]),
                     np.arctan2(-R[..., 1, 2], np.hypot(R[..., 1, 0], R[..., 1, 1])),
                     np.arctan2(R[..., 1, 0], R[..., 1, 1])], -1)


def euler_yzx(R: np.ndarray) -> np.ndarray:
    """Intrinsic Y-Z-X angles (..., 3) [rad] of R = Ry(a) Rz(b) Rx(c) (scipy's ``as_euler("YZX")``)."""
    R = np.asarray(R, float)
    return np.stack([np.arctan2(-R[..., 2, 0], R[..., 0, 0]),
                     np.arctan2(R[..., 1, 0], np.hypot(R[..., 1, 1], R[..., 1, 2])),
                     np.arctan2(-R[..., 1, 2], R[..., 1, 1])], -1)


@lru_cache(maxsize=4)
def shared_model(geometry: ArmHandGeometry | None = None) -> ArmHandModel:
    """The model built once per geometry and shared (emulator and fusion in one process use the same object;
    each must not interleave calls on its ``data`` from several threads)."""
    return ArmHandModel(geometry)
