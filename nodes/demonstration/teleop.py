"""Teleoperation mapping (paper IV.A): the fused hand drives the UR5 and its gripper.

* translation is relative to the initial position: p_tcp = p_tcp0 + s R_base_tx (p_hand - p_hand0), anchored when
  the mapping engages (first hand frame, and again after every stop, so a resumed stream never makes a jump);
* rotation is absolute in the common frame: R_base_tcp = R_base_tx R_tx_hand R_hand_tcp (palm down = tool down);
* gripper aperture from the thumb-index fingertip distance, a monotonic (non-decreasing, clipped linear) map;
* the TCP target becomes UR5 joint servo targets by the pinocchio robot IK (`sim.kinematics.Kinematics`),
  warm-started from the last target, clamped to the joint limits; a target whose IK does not converge or that
  would jump the joints is not sent (the robot holds the last one) and is counted;
* workspace guard: the TCP target is clamped into a box in the base frame (above the table) and a reach shell
  around the shoulder axis;
* a stale glove stream stops the robot: `on_clock` returns a `Stop` once the last hand frame is older than
  ``stale_s`` (sim time), and the mapping disengages until frames come again; a frame that is already older than
  ``stale_s`` against the robot's clock when it arrives (a backlog) is dropped and counted (``late_frames``).

Pure logic: stamps (sim time, ns) come with the calls; no clock is read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from schemas import EndEffectorTarget, GripperCommand, Header, JointServo, Pose, Stop
from schemas.geometry import make_T
from sim.kinematics import Kinematics



def exp_so3(rv) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector ``rv`` [rad] (Rodrigues)."""
    rv = np.asarray(rv, float)
    th = float(np.linalg.norm(rv))
    K = np.array([[0.0, -rv[2], rv[1]], [rv[2], 0.0, -rv[0]], [-rv[1], rv[0], 0.0]])
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * (K @ K)


def aperture_to_opening(distance, d_min: float, d_max: float, o_min: float, o_max: float):
    """Gripper opening [m] for a thumb-index fingertip distance [m]: linear from (d_min, o_min) to (d_max, o_max),
    clipped outside; monotonic non-decreasing in ``distance`` (any shape)."""
    if not d_max > d_min:
        raise ValueError(f"d_max {d_max} must exceed d_min {d_min}")
    s = np.clip((np.asarray(distance, float) - d_min) / (d_max - d_min), 0.0, 1.0)
    return o_min + s * (o_max - o_min)


@dataclass(frozen=True)
class TeleopParams:
    """The mapping.

    tx_position: transmitter origin in the base frame [m]; tx_rotvec: its orientation (rotation vector) [rad]
        (the common frame). Default: the operator stands beyond the tray side at a safety distance, facing the
        machine (transmitter +x = base -y), so a palm-down hand pointing forward maps to the tool at home.
    hand_tcp_rotvec: R_hand_tcp as a rotation vector [rad] (default: hand x -> tool x, back of hand -> -tool z).
    translation_scale: s [1]. aperture_range: (d_min, d_max) thumb-index distance [m] mapped onto
        opening_range (o_min, o_max) [m] (the gripper's range). grip_force: force limit of gripper commands [N].
        gripper_deadband: smallest opening change that sends a new command [m].
    stale_s: glove stream age that stops the robot [s].
    workspace_min / workspace_max: TCP box in the base frame [m]; reach_min / reach_max: TCP distance range from
        the base z axis through the shoulder [m].
    ik_pos_tol [m] / ik_rot_tol [rad]: IK acceptance; max_joint_jump: largest accepted change of any joint
        between two servo targets [rad]; ik_iterations: IK iterations per frame.
    smoothing_hz: cut-off of the first-order low-pass on the hand pose before the mapping [Hz] (tracker noise and
        physiological tremor would otherwise shake the robot); 0 turns it off.
    """

    tx_position: tuple[float, float, float] = (0.30, 1.00, 0.0)
    tx_rotvec: tuple[float, float, float] = (0.0, 0.0, -np.pi / 2)
    hand_tcp_rotvec: tuple[float, float, float] = (np.pi, 0.0, 0.0)
    translation_scale: float = 1.0
    aperture_range: tuple[float, float] = (0.025, 0.095)
    opening_range: tuple[float, float] = (0.020, 0.090)
    grip_force: float = 25.0
    gripper_deadband: float = 0.002
    stale_s: float = 0.1
    workspace_min: tuple[float, float, float] = (-0.30, -0.60, 0.015)
    workspace_max: tuple[float, float, float] = (0.80, 0.75, 0.70)
    reach_min: float = 0.15
    reach_max: float = 0.85
    ik_pos_tol: float = 1e-3
    ik_rot_tol: float = 1e-2
    max_joint_jump: float = 0.35
    ik_iterations: int = 30
    smoothing_hz: float = 2.0

    def __post_init__(self):
        if not self.stale_s > 0:
            raise ValueError(f"stale_s must be > 0 s, got {self.stale_s}")
        if not self.aperture_range[1] > self.aperture_range[0]:
            raise ValueError(f"aperture_range {self.aperture_range} must be increasing")
        if not self.translation_scale > 0:
            raise ValueError("translation_scale must be > 0")
        if not self.smoothing_hz >= 0:
            raise ValueError("smoothing_hz must be >= 0")

    @property
    def T_base_tx(self) -> np.ndarray:
        return make_T(Rotation.from_rotvec(self.tx_rotvec).as_matrix(), self.tx_position)

    @property
    def R_hand_tcp(self) -> np.ndarray:
        return Rotation.from_rotvec(self.hand_tcp_rotvec).as_matrix()


class TeleopMapping:
    """Fused hand in, robot commands out.

    ``on_joint_states(q, stamp_ns)``: the robot's measured joints (seed of the IK and the anchor of the relative
    translation). ``on_hand(stamp_ns, T_tx_hand, thumb_tip, index_tip)``: one fused hand frame (hand pose and the
    two fingertip sensor positions in the transmitter frame) -> [("ee_target", EndEffectorTarget), ("servo",
    JointServo), ("gripper", GripperCommand)] (servo only when the IK succeeded, gripper only on a change).
    ``on_clock(stamp_ns)`` -> [("stop", Stop)] once when the glove stream is stale, else []."""

    def __init__(self, cell, params: TeleopParams = TeleopParams(), kinematics: Kinematics | None = None):
        self.p = params
        self.cell = cell
        self.kin = kinematics or Kinematics(cell)
        self.T_base_tx = params.T_base_tx
        self.R_hand_tcp = params.R_hand_tcp
        self.q_meas: np.ndarray | None = None
        self.q_target: np.ndarray | None = None
        self.engaged = False
        self.p_hand0 = self.p_tcp0 = None
        self.last_hand_ns: int | None = None
        self.last_opening: float | None = None
        self.stopped_reason = ""
        self.rejected = 0
        self.clamped = 0
        self._T_f: np.ndarray | None = None  # low-passed hand pose in the base frame
        self.clock_ns: int | None = None  # the robot's newest stamp (joint states / clock)
        self.late_frames = 0

    def on_joint_states(self, q, stamp_ns: int | None = None):
        self.q_meas = np.asarray(q, float).copy()
        if stamp_ns is not None:
            self.clock_ns = int(stamp_ns) if self.clock_ns is None else max(self.clock_ns, int(stamp_ns))
        return None

    def opening(self, thumb_tip, index_tip) -> float:
        """Gripper opening [m] for the two fingertip positions [m]."""
        d = float(np.linalg.norm(np.asarray(thumb_tip, float) - np.asarray(index_tip, float)))
        return float(aperture_to_opening(d, *self.p.aperture_range, *self.p.opening_range))

    def guard(self, p: np.ndarray) -> tuple[np.ndarray, bool]:
        """The TCP position clamped into the workspace (box and reach shell); (position, whether clamped)."""
        q = np.clip(p, self.p.workspace_min, self.p.workspace_max)
        r = float(np.hypot(q[0], q[1]))
        if r < self.p.reach_min:
            u = q[:2] / r if r > 1e-9 else np.array([1.0, 0.0])
            q[:2] = u * self.p.reach_min
        d = np.array([q[0], q[1], q[2] - 0.089])  # from the shoulder (UR5 shoulder height 89 mm)
        n = float(np.linalg.norm(d))
        if n > self.p.reach_max:
            q = d * (self.p.reach_max / n) + np.array([0.0, 0.0, 0.089])
        return q, bool(np.any(np.abs(q - p) > 1e-12))

    def _smooth(self, T: np.ndarray, dt: float) -> np.ndarray:
        if self._T_f is None or self.p.smoothing_hz <= 0 or dt <= 0:
            self._T_f = T.copy()
            return self._T_f
        a = 1.0 - np.exp(-2.0 * np.pi * self.p.smoothing_hz * dt)
        Tf = self._T_f
        Tf[:3, 3] += a * (T[:3, 3] - Tf[:3, 3])
        rv = pin.log3(Tf[:3, :3].T @ T[:3, :3])  # the same maps as log_so3 / exp_so3, one matrix each in C++
        Tf[:3, :3] = Tf[:3, :3] @ pin.exp3(a * rv)
        return Tf

    def on_hand(self, stamp_ns: int, T_tx_hand: np.ndarray, thumb_tip, index_tip) -> list:
        if self.clock_ns is not None and (self.clock_ns - int(stamp_ns)) * 1e-9 > self.p.stale_s:
            self.late_frames += 1  # already stale when it arrives (a backlog): it must not drive the robot
            return []
        dt = 0.0 if self.last_hand_ns is None else (int(stamp_ns) - self.last_hand_ns) * 1e-9
        self.last_hand_ns = int(stamp_ns)
        if self.q_meas is None and self.q_target is None:
            return []  # no robot state yet: nothing to anchor on
        if not self.engaged:
            self._T_f = None
        T_b_hand = self._smooth(self.T_base_tx @ T_tx_hand, dt)
        if not self.engaged:
            q0 = self.q_meas if self.q_meas is not None else self.q_target
            self.p_hand0 = T_b_hand[:3, 3].copy()
            self.p_tcp0 = self.kin.T_base_tcp(q0)[:3, 3].copy()
            self.q_target = q0.copy()
            self.engaged = True
            self.stopped_reason = ""
        p = self.p_tcp0 + self.p.translation_scale * (T_b_hand[:3, 3] - self.p_hand0)
        p, clamped = self.guard(p)
        self.clamped += int(clamped)
        R = T_b_hand[:3, :3] @ self.R_hand_tcp
        T = make_T(R, p)
        h = Header(stamp_ns=int(stamp_ns), frame_id="base")
        opening = self.opening(thumb_tip, index_tip)
        out = [("ee_target", EndEffectorTarget(header=h, pose=Pose.from_matrix(T), gripper_opening=opening))]
        res = self.kin.ik(T, self.q_target, max_iterations=self.p.ik_iterations, pos_tol=1e-5, rot_tol=1e-4)
        ok = res.position_error <= self.p.ik_pos_tol and res.rotation_error <= self.p.ik_rot_tol
        if ok and np.max(np.abs(res.q - self.q_target)) <= self.p.max_joint_jump:
            self.q_target = res.q
            out.append(("servo", JointServo(header=h, joint_names=list(self.cell.arm_joint_names),
                                            position=res.q.copy())))
        else:
            self.rejected += 1
        if self.last_opening is None or abs(opening - self.last_opening) >= self.p.gripper_deadband:
            self.last_opening = opening
            out.append(("gripper", GripperCommand(header=h, action="position", position=opening,
                                                  force=self.p.grip_force)))
        return out

    def disengage(self, reason: str) -> None:
        """Stop mapping without a stop command (the stream ended on purpose: the master commands the robot now);
        the next hand frame re-anchors."""
        self.engaged = False
        self.last_hand_ns = None
        self._T_f = None
        self.stopped_reason = reason

    def on_clock(self, stamp_ns: int) -> list:
        self.clock_ns = int(stamp_ns) if self.clock_ns is None else max(self.clock_ns, int(stamp_ns))
        if not self.engaged or self.last_hand_ns is None:
            return []
        age = (int(stamp_ns) - self.last_hand_ns) * 1e-9
        if age > self.p.stale_s:
            self.engaged = False
            self.stopped_reason = f"glove stream stale: last hand frame {age:.3f} s old > {self.p.stale_s} s"
            return [("stop", Stop(header=Header(stamp_ns=int(stamp_ns), frame_id="base"),
                                  reason=self.stopped_reason))]
        return []
