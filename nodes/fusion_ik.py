"""fusion_ik: the glove's IMUs corrected by the Liberty fingertips (paper Eq. 1-3), then the teleoperation mapping.

Consumes ``imu`` (pbd.GloveImu), ``liberty`` (pbd.TrackerFrame) from the glove and the robot's ``joint_states``
(pbd.JointState, also its sim clock). Per Liberty frame it publishes

  ``hand_joints`` pbd.HandJoints   the 27 arm-hand joints: arm from the IMUs, fingers fused (Eq. 3, joint limits)
  ``fingertips``  pbd.PoseArray    the five fused fingertip sensor poses in ``liberty_tx``
  ``ee_target``   pbd.EndEffectorTarget  the TCP target (translation relative to the initial position, rotation
                                          absolute in the common frame, workspace guard) and the gripper opening
  ``servo``       pbd.JointServo   the UR5 joint target of the robot IK (pinocchio), within the joint limits
  ``gripper``     pbd.GripperCommand  opening from the thumb-index distance (monotonic), on change

and on a ``joint_states`` sample when the glove stream is older than ``stale_s`` of sim time, ``stop``
(pbd.Stop, once); the mapping re-anchors when frames come again. Logic: `nodes.demonstration.fusion.FusionIK`
and `nodes.demonstration.teleop.TeleopMapping`.

``enable`` (pbd.Enable from ``master/enable``, optional): fusion_ik follows the switch of the glove (``follow``,
`nodes.switch`). While the glove is switched on the mapping drives the robot and a stale stream stops it; when the
master switches the glove off the teaching is over and the master commands the robot: the mapping disengages
without a stop (the glove's silence is then no fault), buffered frames are discarded and nothing is published until
the glove is switched on again. Without the input (``start_enabled`` true) the node works from the start.

The three inputs are handled in sim-stamp order (`StampMerge`), not in the order they happen to arrive: a message
waits until every input has delivered one stamped at or after it, or until a newer one is ``reorder_s`` of sim
time ahead of it (a stream that went quiet). So which IMU frame and which robot state a Liberty frame meets is
fixed by the stamps, the node's outputs are a function of its input streams, and ``pbd replay --through
fusion_ik`` reproduces them. Messages stamped before what was already handled (a backlog) are handled at once.
A stale glove stream is therefore seen ``reorder_s`` later than ``stale_s`` (the robot's state waits for it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pbd.contract import Input, Logic, NodeSpec, Output, param
from schemas import (Enable, EndEffectorTarget, GloveImu, GripperCommand, HandJoints, JointServo, JointState,
                     PoseArray, Stop, TrackerFrame)

from nodes.switch import Switch


@dataclasses.dataclass(frozen=True)
class FusionIKNodeParams:
    w_x: float = param(0.97, unit="1/m", doc="Eq. (2) position weight", ge=0)
    w_r: float = param(0.02, unit="1/rad", doc="Eq. (2) rotation weight", ge=0)
    w_s: float = param(0.01, unit="1/rad", doc="Eq. (2) similarity weight (to the IMU angles)", ge=0)
    iterations: int = param(1, unit="1", doc="Gauss-Newton iterations per Liberty frame (warm-started)", ge=1)
    stale_s: float = param(0.1, unit="s", doc="glove stream age (sim time) that stops the robot", gt=0)
    smoothing_hz: float = param(2.0, unit="Hz", doc="low-pass of the hand pose before the mapping; 0: off", ge=0)
    translation_scale: float = param(1.0, unit="1", doc="robot displacement per hand displacement", gt=0)
    grip_force: float = param(25.0, unit="N", doc="force limit of the gripper commands", gt=0)
    reorder_s: float = param(0.02, unit="s", doc="how long (sim time) a message waits for the other inputs to "
                                                 "catch up before it is handled in stamp order", ge=0)
    follow: str = param("glove", doc="the instance whose pbd.Enable (from master/enable) fusion_ik follows")
    start_enabled: bool = param(True, doc="map the glove onto the robot before any pbd.Enable for ``follow``")

    def __post_init__(self):
        if abs(self.w_x + self.w_r + self.w_s - 1.0) > 1e-6:
            raise ValueError(f"w_x + w_r + w_s must be 1, got {self.w_x + self.w_r + self.w_s:.6g}")


class StampMerge:
    """Merge of several input streams into sim-stamp order. ``push(stream, stamp_ns, msg)`` returns the messages
    now due, as (stream, msg) in (stamp, stream rank) order: those stamped at or before every stream's newest
    stamp (each stream is in stamp order itself), and those ``hold_ns`` or more behind the newest stamp of any
    stream. A message stamped before the last one released is due at once (``late`` counts them). ``flush()``
    releases everything. ``streams``: the names in rank order (ties of stamps go in this order)."""

    def __init__(self, streams: tuple[str, ...], hold_ns: int):
        self.rank = {s: i for i, s in enumerate(streams)}
        self.hold_ns = int(hold_ns)
        self.newest: dict[str, int] = {}
        self.buf: list = []  # heap of (stamp, rank, n, stream, msg)
        self.released = None
        self.late = 0
        self._n = 0

    def push(self, stream: str, stamp_ns: int, msg) -> list:
        import heapq

        stamp_ns = int(stamp_ns)
        if self.released is not None and stamp_ns < self.released:
            self.late += 1
            return [(stream, msg)]
        self.newest[stream] = max(self.newest.get(stream, stamp_ns), stamp_ns)
        self._n += 1
        heapq.heappush(self.buf, (stamp_ns, self.rank[stream], self._n, stream, msg))
        low = min(self.newest.values()) if len(self.newest) == len(self.rank) else None
        top = max(self.newest.values())
        out = []
        while self.buf and ((low is not None and self.buf[0][0] <= low) or top - self.buf[0][0] >= self.hold_ns):
            st, _, _, name, m = heapq.heappop(self.buf)
            self.released = st
            out.append((name, m))
        return out

    def clear(self) -> int:
        """Discard what is buffered (the streams start over); returns how many messages were dropped."""
        n = len(self.buf)
        self.buf.clear()
        self.newest.clear()
        self.released = None
        return n

    def flush(self) -> list:
        import heapq

        out = []
        while self.buf:
            st, _, _, name, m = heapq.heappop(self.buf)
            self.released = st
            out.append((name, m))
        return out


class FusionIKLogic(Logic):
    def __init__(self, params: FusionIKNodeParams):
        super().__init__(params)
        from nodes.demonstration.fusion import FusionIK, FusionParams
        from nodes.demonstration.teleop import TeleopMapping, TeleopParams

        p = params
        self.fusion = FusionIK(FusionParams(w_x=p.w_x, w_r=p.w_r, w_s=p.w_s, iterations=p.iterations))
        self.mapping = TeleopMapping(self.cell, TeleopParams(stale_s=p.stale_s, smoothing_hz=p.smoothing_hz,
                                                             translation_scale=p.translation_scale,
                                                             grip_force=p.grip_force))
        self._names = list(self.cell.arm_joint_names)
        # at equal stamps: the robot state first (the glove publishes what the sim clock made due), then the IMUs
        self.merge = StampMerge(("joint_states", "imu", "liberty"), int(round(p.reorder_s * 1e9)))
        self.switch = Switch(p.follow, p.start_enabled)
        self.discarded = 0  # messages buffered when the glove was switched off, or received while it was off

    def on_enable(self, msg: Enable):
        if not self.switch.update(msg) or self.switch.on:
            return None
        # off: the teaching is over, the master commands the robot; the glove's silence is no fault
        self.discarded += self.merge.clear()
        self.mapping.disengage(f"glove switched off ({msg.reason})" if msg.reason else "glove switched off")
        return None

    def _merged(self, stream: str, msg):
        if not self.switch.on:
            self.discarded += 1
            return None
        out = []
        for name, m in self.merge.push(stream, msg.header.stamp_ns, msg):
            out += getattr(self, "_" + name)(m) or []
        return out

    def on_imu(self, msg: GloveImu):
        return self._merged("imu", msg)

    def on_liberty(self, msg: TrackerFrame):
        return self._merged("liberty", msg)

    def on_joint_states(self, msg: JointState):
        return self._merged("joint_states", msg)

    def close(self):
        out = []
        for name, m in self.merge.flush():
            out += getattr(self, "_" + name)(m) or []
        return out

    def _imu(self, msg: GloveImu):
        return self.fusion.on_imu(msg)

    def _liberty(self, msg: TrackerFrame):
        out = self.fusion.on_liberty(msg)
        if out is None:
            return None
        tips = out[1][1].positions
        return out + self.mapping.on_hand(msg.header.stamp_ns, self.fusion.T_tx_hand, tips[0], tips[1])

    def _joint_states(self, msg: JointState):
        names = list(msg.name)
        if sorted(names) != sorted(self._names):
            raise ValueError(f"joint_states names {names} are not the arm's {self._names}")
        q = np.asarray(msg.position)[[names.index(n) for n in self._names]]
        self.mapping.on_joint_states(q, msg.header.stamp_ns)
        return self.mapping.on_clock(msg.header.stamp_ns)


NODE = NodeSpec(
    name="fusion_ik", logic=FusionIKLogic, params=FusionIKNodeParams, needs_cell=True,
    inputs={
        "imu": Input(GloveImu, source="glove/imu", policy="all", doc="Cobra segment orientations"),
        "liberty": Input(TrackerFrame, source="glove/liberty", policy="all", doc="Liberty sensor poses"),
        "joint_states": Input(JointState, source="sim_robot/joint_states", policy="all",
                              doc="the robot's joints (IK seed, anchor) and sim clock (staleness)"),
        "enable": Input(Enable, policy="all", required=False,
                        doc="wire to master/enable: the glove's switch (follow), teaching on / over"),
    },
    outputs={
        "hand_joints": Output(HandJoints, doc="27 calibrated arm-hand joints"),
        "fingertips": Output(PoseArray, doc="fused fingertip sensor poses in liberty_tx"),
        "ee_target": Output(EndEffectorTarget, doc="TCP target in base + gripper opening"),
        "servo": Output(JointServo, doc="UR5 joint servo target"),
        "gripper": Output(GripperCommand, doc="gripper opening from the thumb-index distance"),
        "stop": Output(Stop, doc="the glove stream went stale"),
    },
)
