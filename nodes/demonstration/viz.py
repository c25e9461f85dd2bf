"""Rerun mappings of the demonstration family's messages (registered with the mirror by ``nodes``): the glove.

The operator's hand as the tracker sees it: the sensors' positions, and, when one is the wrist, a line from it to
each fingertip (a ``fingertips`` PoseArray of fusion_ik is drawn the same way by the cell's PoseArray mapping);
the fused hand joints and each IMU's rotation angle as plots; the teleoperation target as a frame.

===================================  ==========================================================
TrackerFrame                         Points3D of the sensors (names shown for 3 or fewer), ``.../hand``
                                     LineStrips3D wrist -> fingertips
HandJoints                           Scalars per joint at ``.../position/<name>`` (Signals tab)
GloveImu                             Scalars ``.../angle/<sensor>``: rotation angle of each IMU (rad)
EndEffectorTarget                    Transform3D + axes; Scalars ``.../gripper_opening``
===================================  ==========================================================
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from nodes.viz import log_named_poses
from pbd.rerun_blueprint import SIGNALS
from pbd.rerun_mirror import AXIS_M, Mirror, child, mapper, transform
from schemas import EndEffectorTarget, GloveImu, HandJoints, TrackerFrame


@mapper(TrackerFrame)
def _tracker(m: Mirror, ent, msg: TrackerFrame):
    log_named_poses(m, ent, msg.sensor_names, msg.positions)


@mapper(HandJoints, views={SIGNALS: ("position",)})
def _hand_joints(m: Mirror, ent, msg: HandJoints):
    m.scalars(child(ent, "position"), msg.name, msg.position)


@mapper(GloveImu, views={SIGNALS: ("angle",)})
def _imu(m: Mirror, ent, msg: GloveImu):
    w = np.clip(np.abs(msg.orientations[:, 0]), 0.0, 1.0) if len(msg.orientations) else np.zeros(0)
    m.scalars(child(ent, "angle"), msg.sensor_names, 2.0 * np.arccos(w))


@mapper(EndEffectorTarget, views={SIGNALS: ("gripper_opening",)})
def _ee_target(m: Mirror, ent, msg: EndEffectorTarget):
    m.log(ent, transform(msg.pose), rr.TransformAxes3D(AXIS_M))
    m.scalar(child(ent, "gripper_opening"), msg.gripper_opening)
