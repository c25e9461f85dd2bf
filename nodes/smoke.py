"""Smoke-test nodes: a pose source and a rigid-transform node, the smallest pipeline that exercises the runtime.

The source's poses move on a circle and are stamped with its own simulated clock (tick count / tick_hz), so what
it publishes depends only on its parameters and a recorded run replays bit for bit through ``transform``
(``pbd replay tests/fixtures/smoke.mcap --through transform``). ``pbd describe smoke:SOURCE`` and
``pbd describe smoke:TRANSFORM`` list the streams and parameters.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pbd.contract import Input, Logic, NodeSpec, Output, param
from schemas import Header, Pose, PoseStamped
from schemas.geometry import mat_to_quat, quat_to_mat


@dataclasses.dataclass(frozen=True)
class SourceParams:
    tick_hz: float = param(50.0, unit="Hz", doc="publication rate", gt=0)
    radius: float = param(0.2, unit="m", doc="circle radius", ge=0)
    omega: float = param(1.0, unit="rad/s", doc="angular speed")
    height: float = param(0.5, unit="m", doc="z of the circle")


class CircleSource(Logic):
    def __init__(self, params: SourceParams):
        super().__init__(params)
        self.n = 0

    def on_tick(self):
        p = self.params
        t = self.n / p.tick_hz
        self.n += 1
        a = p.omega * t
        pos = np.array([p.radius * math.cos(a), p.radius * math.sin(a), p.height])
        q = np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])
        msg = PoseStamped(header=Header(stamp_ns=round(t * 1e9), frame_id="world"), child_frame_id="tracked",
                          pose=Pose(position=pos, orientation=q))
        return [("pose", msg)]


def transform_pose(msg: PoseStamped, offset, yaw: float, frame: str) -> PoseStamped:
    """T_frame_child = T_frame_input @ T_input_child."""
    T = np.eye(4)
    T[:3, :3] = quat_to_mat([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    T[:3, 3] = offset
    out = T @ msg.pose.matrix()
    return PoseStamped(header=Header(stamp_ns=msg.header.stamp_ns, frame_id=frame), child_frame_id=msg.child_frame_id,
                       pose=Pose(position=out[:3, 3], orientation=mat_to_quat(out[:3, :3])))


@dataclasses.dataclass(frozen=True)
class TransformParams:
    offset: tuple[float, float, float] = param((0.5, 0.0, 0.1), unit="m", doc="translation of T_frame_input")
    yaw: float = param(0.0, unit="rad", doc="rotation about z of T_frame_input")
    frame: str = param("base", doc="name of the output frame")


class Transform(Logic):
    def on_pose(self, msg):
        p = self.params
        return [("pose", transform_pose(msg, p.offset, p.yaw, p.frame))]


SOURCE = NodeSpec(name="source", logic=CircleSource, params=SourceParams,
                  outputs={"pose": Output(PoseStamped, doc="a pose on a circle")})

TRANSFORM = NodeSpec(name="transform", logic=Transform, params=TransformParams,
                     inputs={"pose": Input(PoseStamped, source="source/pose", policy="all", timeout_s=2.0)},
                     outputs={"pose": Output(PoseStamped, tolerance=1e-9)})
