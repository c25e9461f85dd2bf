"""Fusion IK (paper III.B, Eq. 1-3): correct the drifting IMU joint angles with the Liberty fingertip poses.

Per finger, with q its four joint angles, x = f(q) and R the fingertip sensor's position and orientation from
forward kinematics (pinocchio, the shared `ArmHandModel`'s hand model, in the hand frame), the goal the Liberty
fingertip pose expressed in the hand frame (through the wrist sensor), and q_imu the Cobra's joint angles:

    dtheta = arccos((trace(R^-1 R_goal) - 1) / 2)                                                  (1)
    C(q)   = w_x ||x - x_goal|| + w_r dtheta + w_s ||q - q_imu||                                    (2)
    q*     = argmin_{q in [q-, q+]} C(q)                                                            (3)

The norms are not squared (as written in the paper), so C is not smooth where a term vanishes; the solver minimises
the Charbonnier-smoothed C (each norm ||r|| read as sqrt(||r||^2 + eps^2), ``eps_*`` far below the sensors'
noise) by iteratively reweighted Gauss-Newton: each iteration weighs the squared residuals by w / sqrt(||r||^2 +
eps^2) (a majorizer of the smoothed cost), takes the Gauss-Newton step over the pinocchio Jacobians and projects it
onto the joint limits. All five fingers are solved together as one block-diagonal system (their joints are
disjoint), warm-started from the last frame's solution, a fixed small number of iterations per frame.

Dropouts are bridged, never turned into a jump: while a fingertip sensor is marked invalid its finger follows the
IMU angles plus the correction (q* - q_imu) it had at its last valid frame; a hand (wrist sensor) dropout keeps
the last good hand pose, as the driver holds it. A returning sensor is blended in over ``reacquire_s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from schemas import GloveImu, HandJoints, Header, PoseArray, TrackerFrame
from schemas.geometry import quat_to_mat

from .hand_model import FINGERS, IMU_SEGMENTS, LIBERTY_SENSORS, ArmHandModel, shared_model


def rotation_angle(R: np.ndarray, R_goal: np.ndarray) -> np.ndarray:
    """Eq. (1): the angle [rad] between rotations, arccos((trace(R^-1 R_goal) - 1) / 2), for (3, 3) or (..., 3, 3)
    inputs (clipped into arccos's domain)."""
    R, R_goal = np.asarray(R, float), np.asarray(R_goal, float)
    tr = np.einsum("...ji,...ji->...", R, R_goal)  # trace(R^T R_goal)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of rotation matrices (..., 3, 3); exact below pi - 1e-6."""
    w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(w, axis=-1)
    c = (np.einsum("...ii->...", R) - 1.0) / 2.0
    th = np.arctan2(s, c)
    k = np.where(s > 1e-12, th / np.maximum(s, 1e-12), 1.0)
    return w * k[..., None]


@dataclass(frozen=True)
class FusionParams:
    """Weights of Eq. (2) and the solver.

    w_x: position weight [1/m]; w_r: rotation weight [1/rad]; w_s: similarity weight [1/rad]. Non-negative and
        summing to one (the paper's rule). The defaults trust the Liberty: a 1 mm tip error costs as much as a
        0.1 rad departure from the IMU angles, so the distal joints (2 cm levers) still follow the tip.
    iterations: Gauss-Newton iterations per frame (warm-started) [1]. One: at the Liberty's 240 Hz the solution
        moves little from frame to frame; a second step, for twice the time, lowers the fused fingertips' p95
        error by 0.01 mm over 30-40 s (`pbd bench fusion`, seeds 0-2) and by 0.09 mm over 120 s (seed 0: 1.38
        against 1.46 mm, the target being 2 mm). eps_x [m], eps_r [rad], eps_s [rad]: the
        Charbonnier smoothing of the three norms. damping: Levenberg-Marquardt term added to the normal
        equations [1/rad^2]. max_step: largest joint change per iteration [rad].
    reacquire_s: a fingertip sensor back from a dropout is blended in over this long [s] (Liberty frames at
        240 Hz), so the correction grown during the bridge is not applied in one frame.
    """

    w_x: float = 0.97
    w_r: float = 0.02
    w_s: float = 0.01
    iterations: int = 1
    eps_x: float = 5e-5
    eps_r: float = 5e-4
    eps_s: float = 5e-4
    damping: float = 0.05
    max_step: float = 0.3
    reacquire_s: float = 0.1

    def __post_init__(self):
        w = (self.w_x, self.w_r, self.w_s)
        if not all(np.isfinite(v) and v >= 0 for v in w):
            raise ValueError(f"weights must be finite and >= 0, got w_x={self.w_x}, w_r={self.w_r}, w_s={self.w_s}")
        if abs(sum(w) - 1.0) > 1e-6:
            raise ValueError(f"weights must sum to one, got {sum(w):.6g}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"iterations must be an int >= 1, got {self.iterations!r}")
        for nm in ("eps_x", "eps_r", "eps_s", "max_step", "reacquire_s"):
            if not getattr(self, nm) > 0:
                raise ValueError(f"{nm} must be > 0, got {getattr(self, nm)}")
        if not self.damping >= 0:
            raise ValueError(f"damping must be >= 0, got {self.damping}")


class FingerIK:
    """The per-finger problem of Eq. (2)-(3) for all five fingers at once, on the hand-only model."""

    def __init__(self, params: FusionParams = FusionParams(), model: ArmHandModel | None = None):
        self.params = params
        self.m = model or shared_model()
        self.hm = self.m.hand
        self.hd = self.hm.createData()  # own data: the emulator may share the model object
        self.lo, self.hi = self.m.hand_lower, self.m.hand_upper
        self.tip_ids = [int(i) for i in self.m.hand_tip_ids]
        self._eye = np.eye(4)[None]
        if self.hm.nv != 20 or [self.hm.joints[j].idx_v for j in range(1, self.hm.njoints)] != list(range(20)):
            raise ValueError("the hand model must have 20 one-dof finger joints, four per finger in order")
        # p @ _skew -> the skew matrices [p]x (..., 9)
        self._skew = np.zeros((3, 9))
        for (r, c), (k, sgn) in {(0, 1): (2, -1), (0, 2): (1, 1), (1, 0): (2, 1), (1, 2): (0, -1),
                                 (2, 0): (1, -1), (2, 1): (0, 1)}.items():
            self._skew[k, 3 * r + c] = sgn
        p = params
        self._w2 = np.array([p.w_x, p.w_r, p.w_s])
        self._eps2 = np.array([p.eps_x, p.eps_r, p.eps_s]) ** 2

    def tips(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions (5, 3), rotations (5, 3, 3)) of the fingertip sensors in the hand frame at ``q`` (20,)."""
        pin.framesForwardKinematics(self.hm, self.hd, q)
        oMf = self.hd.oMf
        T = np.array([oMf[i].homogeneous for i in self.tip_ids])
        return T[:, :3, 3], T[:, :3, :3]

    def cost(self, q, p_goal, R_goal, q_imu) -> np.ndarray:
        """Eq. (2) per finger (5,) at ``q`` (20,) (unsmoothed)."""
        p, R = self.tips(np.asarray(q, float))
        w = self.params
        return (w.w_x * np.linalg.norm(p - p_goal, axis=1) + w.w_r * rotation_angle(R, R_goal)
                + w.w_s * np.linalg.norm((np.asarray(q) - q_imu).reshape(5, 4), axis=1))

    def solve(self, p_goal: np.ndarray, R_goal: np.ndarray, q_imu: np.ndarray, q0: np.ndarray,
              iterations: int | None = None) -> np.ndarray:
        """Eq. (3) for the five fingers: goals ``p_goal`` (5, 3) [m] and ``R_goal`` (5, 3, 3) in the hand frame,
        IMU angles ``q_imu`` (20,), warm start ``q0`` (20,); returns q* (20,) within the limits.

        One pinocchio pass per iteration (``computeJointJacobians``: the joint Jacobians of the whole hand in the
        hand frame, then the frame placements); each fingertip's Jacobian is read off the hand's (its four
        columns, the linear part moved from the frame origin to the tip: v_tip = v + w x p_tip, as pinocchio's
        LOCAL_WORLD_ALIGNED frame Jacobian), and the five 4x4 systems are solved as one batch. The work per frame
        is a fixed number of numpy calls on small arrays, whatever the fingers do."""
        w = self.params
        hm, hd, oMf, ids = self.hm, self.hd, self.hd.oMf, self.tip_ids
        log3 = pin.log3
        q = np.clip(np.asarray(q0, float), self.lo, self.hi)
        q_imu = np.asarray(q_imu, float)
        Rg = np.asarray(R_goal, float)
        wts, eps2 = self._w2, self._eps2
        for _ in range(iterations or w.iterations):
            pin.computeJointJacobians(hm, hd, q)
            pin.updateFramePlacements(hm, hd)
            T = np.array([oMf[i].homogeneous for i in ids])  # (5, 4, 4) tip sensor poses in the hand frame
            p, Rt = T[:, :3, 3], T[:, :3, :3].transpose(0, 2, 1)
            J = hd.J.reshape(6, 5, 4).transpose(1, 0, 2)  # (5, 6, 4): each finger's own four columns
            Ja = J[:, 3:]
            # rows: d(p_tip)/dq = J_lin - [p_tip]x J_ang, d log(R^T R_goal)/dq = -R^T J_ang
            J6 = np.concatenate([J[:, :3] - (p @ self._skew).reshape(5, 3, 3) @ Ja, -(Rt @ Ja)], axis=1)
            rr = np.array([log3(m) for m in Rt @ Rg])  # log(R^T R_goal), in the tip frame
            r6 = np.concatenate([p - p_goal, rr], axis=1)  # (5, 6)
            rs = (q - q_imu).reshape(5, 4)
            # IRLS weights w / sqrt(||r||^2 + eps^2) of the position, rotation and similarity norms
            n2 = np.concatenate([(r6 * r6).reshape(5, 2, 3).sum(axis=2), (rs * rs).sum(axis=1, keepdims=True)], 1)
            o = wts / np.sqrt(n2 + eps2)  # (5, 3)
            JtW = J6.transpose(0, 2, 1) * np.repeat(o[:, :2], 3, axis=1)[:, None, :]
            H = JtW @ J6 + (o[:, 2] + w.damping)[:, None, None] * self._eye
            g = (JtW @ r6[:, :, None])[:, :, 0] + o[:, 2:] * rs
            dq = -np.linalg.solve(H, g[:, :, None]).reshape(20)
            s = np.max(np.abs(dq))
            if s > w.max_step:
                dq *= w.max_step / s
            q = np.clip(q + dq, self.lo, self.hi)
        return q


def _quat_maps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant linear maps of the quaternion conversions below (R flattened row-major, index 3 r + c).

    Q2R (16, 9): the outer product q q^T of a unit quaternion (w, x, y, z), flattened, to the rotation matrix in
    the homogeneous form (R00 = ww + xx - yy - zz, R01 = 2 (xy - wz), ...). R2Q (9, 16) and ONE (16,): the
    rotation matrix to the four Shepperd candidates, row k = 4 q_k (w, x, y, z): row 0 = (1 + tr, R21 - R12,
    R02 - R20, R10 - R01), row 1 = (R21 - R12, 1 + R00 - R11 - R22, R01 + R10, R02 + R20), and so on (the
    candidate matrix is symmetric)."""
    q2r = np.zeros((16, 9))
    w, x, y, z = range(4)
    terms = ({(w, w): 1, (x, x): 1, (y, y): -1, (z, z): -1}, {(x, y): 2, (w, z): -2}, {(x, z): 2, (w, y): 2},
             {(x, y): 2, (w, z): 2}, {(w, w): 1, (x, x): -1, (y, y): 1, (z, z): -1}, {(y, z): 2, (w, x): -2},
             {(x, z): 2, (w, y): -2}, {(y, z): 2, (w, x): 2}, {(w, w): 1, (x, x): -1, (y, y): -1, (z, z): 1})
    for e, t in enumerate(terms):
        for (i, j), c in t.items():
            q2r[4 * i + j, e] = c
    r2q, one = np.zeros((9, 16)), np.zeros(16)
    for k, signs in enumerate(((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))):  # the diagonal: 4 q_k^2
        one[5 * k] = 1.0
        for d, sg in enumerate(signs):
            r2q[4 * d, 5 * k] = sg
    # off the diagonal, 4 q_k q_l: with w, a difference (R21 - R12, R02 - R20, R10 - R01); else a sum
    for (k, l), (a, b, sg) in {(w, x): (7, 5, -1), (w, y): (2, 6, -1), (w, z): (3, 1, -1),
                               (x, y): (1, 3, 1), (x, z): (2, 6, 1), (y, z): (5, 7, 1)}.items():
        for i, j in ((k, l), (l, k)):
            r2q[a, 4 * i + j] = 1.0
            r2q[b, 4 * i + j] = sg
    return q2r, r2q, one


_Q2R, _R2Q, _R2Q_ONE = _quat_maps()


def _quat_wxyz_to_R(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (w, x, y, z), normalized first (as
    `schemas.geometry.quat_to_mat`, in a few numpy calls: the glove's 18 or 6 sensors every frame)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    qq = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    return (qq @ _Q2R).reshape(q.shape[:-1] + (3, 3))


def _R_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) (w, x, y, z), w >= 0, of rotation matrices (..., 3, 3): Shepperd's method,
    vectorized (each matrix takes the candidate of its largest of 1 + trace, 1 + R00 - R11 - R22, ...: the row
    4 q_k q with the largest |q_k|)."""
    R = np.asarray(R, float)
    cand = (R.reshape(R.shape[:-2] + (9,)) @ _R2Q + _R2Q_ONE).reshape(R.shape[:-2] + (4, 4))
    k = np.argmax(np.diagonal(cand, axis1=-2, axis2=-1), axis=-1)[..., None, None]
    q = np.take_along_axis(cand, np.broadcast_to(k, k.shape[:-1] + (4,)), axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


class FusionIK:
    """The fusion_ik logic: Cobra IMU frames and Liberty frames in, calibrated hand joints and fingertip poses out.

    ``on_imu(GloveImu)`` stores the IMU joint angles (returns nothing). ``on_liberty(TrackerFrame)`` solves Eq. (3)
    for the fingers with a valid tip sensor (bridging the others) once an IMU frame has arrived, and returns
    [("hand_joints", HandJoints), ("fingertips", PoseArray)]: all 27 joints (arm from the IMUs, fingers fused) and
    the five fused fingertip sensor poses in the transmitter frame (stamp of the Liberty frame). Also kept:
    ``T_tx_hand`` (the hand pose of the last frame), ``q_imu`` (27,), ``q`` (27,) the last output."""

    def __init__(self, params: FusionParams = FusionParams(), model: ArmHandModel | None = None):
        self.params = params
        self.m = model or shared_model()
        self.ik = FingerIK(params, self.m)
        self.q_imu: np.ndarray | None = None
        self.q = np.zeros(27)
        self._q_f: np.ndarray | None = None  # last fused finger joints (warm start)
        self._offset = np.zeros(20)  # q* - q_imu per finger joint at the last valid tip frame
        self.T_tx_hand: np.ndarray | None = None
        self.T_hand_ws_inv = np.linalg.inv(self.m.T_hand_wrist_sensor)
        self._indices: dict = {}  # (stream, sensor names) -> the model's sensors' indices in the message
        self.bridged_frames = 0

    def _index(self, names, want, what) -> np.ndarray:
        key = (what, tuple(names))
        idx = self._indices.get(key)
        if idx is None:
            try:
                idx = np.array([list(names).index(n) for n in want])
            except ValueError as e:
                raise ValueError(f"{what}: sensor names {list(names)} lack one of {list(want)}") from e
            if len(self._indices) > 16:  # the names of one glove do not change; a bound all the same
                self._indices.clear()
            self._indices[key] = idx
        return idx

    def on_imu(self, msg: GloveImu):
        idx = self._index(msg.sensor_names, IMU_SEGMENTS, "imu")
        R = _quat_wxyz_to_R(msg.orientations[idx])
        self.q_imu = self.m.joints_from_segments(R)
        return None

    def on_liberty(self, msg: TrackerFrame):
        q_f = self.track(msg)
        if q_f is None:
            return None
        return self._outputs(msg.header.stamp_ns, msg.header.frame_id, q_f)

    def track(self, msg: TrackerFrame) -> np.ndarray | None:
        """`on_liberty` without building the messages: updates the state (``T_tx_hand``, ``q``) and returns the
        fused finger joints (20,), or None before the first IMU frame (`fingertips_tx` gives their tips)."""
        if self.q_imu is None:
            return None  # no IMU angles yet: nothing to correct
        idx = self._index(msg.sensor_names, LIBERTY_SENSORS, "liberty")
        pos = np.asarray(msg.positions)[idx]
        quat = np.asarray(msg.orientations)[idx]
        valid = np.ones(6, bool) if msg.valid is None else np.asarray(msg.valid)[idx] != 0
        Rs = _quat_wxyz_to_R(quat)
        if valid[0] or self.T_tx_hand is None:
            T_ws = np.eye(4)
            T_ws[:3, :3], T_ws[:3, 3] = Rs[0], pos[0]
            self.T_tx_hand = T_ws @ self.T_hand_ws_inv
        Rh, ph = self.T_tx_hand[:3, :3], self.T_tx_hand[:3, 3]
        p_goal = (pos[1:] - ph) @ Rh  # Rh^T (p - ph), row-wise
        R_goal = np.einsum("ji,fjk->fik", Rh, Rs[1:])
        q_imu_f = self.q_imu[7:]
        q_f = self.fuse(p_goal, R_goal, q_imu_f, valid[1:])
        self.q = np.concatenate([self.q_imu[:7], q_f])
        return q_f

    def fuse(self, p_goal, R_goal, q_imu_f, tip_valid) -> np.ndarray:
        """Fused finger joints (20,): Eq. (3) for fingers with a valid tip, the bridge for the others; a finger
        whose tip comes back blends from the bridge into the solution over ``FusionParams.reacquire_s``."""
        q0 = q_imu_f if self._q_f is None else self._q_f
        tip_valid = np.asarray(tip_valid, bool)
        sol = self.ik.solve(p_goal, R_goal, q_imu_f, q0)
        bridge = np.clip(q_imu_f + self._offset, self.m.hand_lower, self.m.hand_upper)
        if self._q_f is None:
            self._blend = np.where(tip_valid, 1.0, 0.0)
        step = 1.0 / max(1.0, self.params.reacquire_s * 240.0)
        self._blend = np.where(tip_valid, np.minimum(self._blend + step, 1.0), 0.0)
        w = np.repeat(self._blend, 4)
        q_f = bridge + w * (sol - bridge)
        self._offset = np.where(np.repeat(tip_valid, 4), q_f - q_imu_f, self._offset)
        self.bridged_frames += int(not tip_valid.all())
        self._q_f = q_f
        return q_f

    def fingertips_tx(self, q_f: np.ndarray) -> np.ndarray:
        """(5, 4, 4) fingertip sensor poses in the transmitter frame for finger joints ``q_f`` at the last hand
        pose."""
        p, R = self.ik.tips(q_f)
        T = np.repeat(np.eye(4)[None], 5, axis=0)
        T[:, :3, :3] = np.einsum("ij,fjk->fik", self.T_tx_hand[:3, :3], R)
        T[:, :3, 3] = p @ self.T_tx_hand[:3, :3].T + self.T_tx_hand[:3, 3]
        return T

    def _outputs(self, stamp_ns: int, frame: str, q_f: np.ndarray) -> list:
        T = self.fingertips_tx(q_f)
        h = Header(stamp_ns=int(stamp_ns), frame_id=frame)
        return [("hand_joints", HandJoints(header=h, name=list(self.m.joint_names), position=self.q.copy())),
                ("fingertips", PoseArray(header=Header(stamp_ns=int(stamp_ns), frame_id=frame),
                                         names=[f"{f}_tip" for f in FINGERS], positions=T[:, :3, 3].copy(),
                                         orientations=_R_to_quat_wxyz(T[:, :3, :3])))]
