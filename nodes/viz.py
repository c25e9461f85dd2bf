"""Rerun mappings of the cell's messages (registered with the mirror by ``nodes``; see pbd.rerun_mirror).

Entity paths mirror the keys (``pbd/<cell>/<node>/<stream>`` -> ``/<cell>/<node>/<stream>``); a mapping may add
children below (``.../position/<joint>``). Quaternions arrive (w, x, y, z) and are handed to rerun as (x, y, z, w).

===================================  ==========================================================
PoseStamped, Pose, EndEffectorTarget  Transform3D + TransformAxes3D (children live in the pose); a
                                     node's stream ``pose`` goes on the node's entity ``/<cell>/<node>``
                                     so that its other streams (clouds in its frame) sit in that frame
PoseArray, TrackerFrame              Points3D (labels = names) + per-pose axes as Arrows3D at ``.../axes``
JointState, HandJoints, JointServo   Scalars per joint at ``.../position/<name>``
DepthImage                           DepthImage, meter = 1 / depth_unit
CameraInfo                           Pinhole (RDF optical frame); a node's stream ``camera_info`` goes on
                                     the entity of the node's ``depth`` stream, ``/<cell>/<node>/depth``,
                                     so the depth image sits under its pinhole (see below)
PointCloud                           Points3D
Path                                 LineStrips3D of the waypoints if its first joints are x, y, z
                                     (Cartesian); always Scalars length, tcp_length, planning_time_s,
                                     waypoints (joint-space paths have nothing to draw in 3D yet)
HoleEstimate                         Transform3D + axes at ``.../pose``, Points3D ``.../candidates``
ObjectPose                           Transform3D + axes, Scalars ``.../fitness``, ``.../rmse``
TaskState                            TextLog + Scalars ``.../progress`` (text: never thinned)
SceneState                           Transform3D + axes per body at ``/<cell>/scene/<body>``
GripperState                         Scalars ``.../opening``, ``.../force``, ``.../grasped``
Contacts                             Points3D at the contact positions (labels = pairs)
the cell                             its static geometry under ``/<cell>/scene`` (sim.rerun_scene)
===================================  ==========================================================

A depth camera node (``depth_camera``: ``pose``, ``camera_info``, ``depth``, ``points``) thus lands as

* ``/<cell>/<node>``          Transform3D of ``pose`` (T_base_<optical>: where the optical frame is)
* ``/<cell>/<node>/depth``    Pinhole of ``camera_info`` + DepthImage of ``depth``: the image is
                              projected into 3D from the optical frame
* ``/<cell>/<node>/points``   Points3D of ``points``, in the optical frame: in place in 3D
"""

from __future__ import annotations

import rerun as rr

from pbd.rerun_mirror import (AXIS_M, MARKER_RADIUS_M, POINT_RADIUS_M, Mirror, axes_arrows, child, mapper,
                              scene_logger, transform, xyzw)
from schemas import (CameraInfo, Contacts, DepthImage, EndEffectorTarget, GripperState, HandJoints, HoleEstimate,
                     JointServo, JointState, ObjectPose, Path as PathMsg, PointCloud, Pose, PoseArray, PoseStamped,
                     SceneState, TaskState, TrackerFrame)


@mapper(Pose)
def _pose(m: Mirror, ent, msg: Pose):
    m.log(ent, transform(msg), rr.TransformAxes3D(AXIS_M))


@mapper(PoseStamped)
def _pose_stamped(m: Mirror, ent, msg: PoseStamped):
    # Convention: a node's stream named ``pose`` is the pose of the node's own frame (a sensor's
    # T_base_<sensor>), so it is logged on the node's entity and every other stream of that node
    # (a point cloud in the sensor frame, say) is drawn in place.
    if ent.rsplit("/", 1)[-1] == "pose" and ent.count("/") == 3:
        ent = ent.rsplit("/", 1)[0]
    m.log(ent, transform(msg.pose), rr.TransformAxes3D(AXIS_M))


@mapper(EndEffectorTarget)
def _ee_target(m: Mirror, ent, msg: EndEffectorTarget):
    m.log(ent, transform(msg.pose), rr.TransformAxes3D(AXIS_M))
    m.scalar(child(ent, "gripper_opening"), msg.gripper_opening)


@mapper(PoseArray)
def _pose_array(m: Mirror, ent, msg: PoseArray):
    m.log(ent, rr.Points3D(msg.positions, labels=msg.names, radii=MARKER_RADIUS_M))
    m.log(child(ent, "axes"), axes_arrows(msg.positions, msg.orientations))


@mapper(TrackerFrame)
def _tracker(m: Mirror, ent, msg: TrackerFrame):
    m.log(ent, rr.Points3D(msg.positions, labels=msg.sensor_names, radii=MARKER_RADIUS_M))
    m.log(child(ent, "axes"), axes_arrows(msg.positions, msg.orientations))


@mapper(JointState, HandJoints)
def _joints(m: Mirror, ent, msg):
    m.scalars(child(ent, "position"), msg.name, msg.position)


@mapper(JointServo)
def _servo(m: Mirror, ent, msg: JointServo):
    m.scalars(child(ent, "position"), msg.joint_names, msg.position)


@mapper(DepthImage)
def _depth(m: Mirror, ent, msg: DepthImage):
    m.log(ent, rr.DepthImage(msg.data, meter=1.0 / msg.depth_unit))


@mapper(CameraInfo)
def _camera_info(m: Mirror, ent, msg: CameraInfo):
    # Convention: a node's ``camera_info`` describes its ``depth`` stream, so the pinhole goes on
    # that entity (the depth image then sits under it) and, like the image, below the node's entity
    # that its ``pose`` places: the camera frame of the pinhole is the node's (optical) frame.
    if ent.rsplit("/", 1)[-1] == "camera_info" and ent.count("/") == 3:
        ent = child(ent.rsplit("/", 1)[0], "depth")
    m.log(ent, rr.Pinhole(focal_length=[msg.fx, msg.fy], principal_point=[msg.cx, msg.cy], width=msg.width,
                          height=msg.height, camera_xyz=rr.ViewCoordinates.RDF))


@mapper(PointCloud)
def _cloud(m: Mirror, ent, msg: PointCloud):
    m.log(ent, rr.Points3D(msg.points, radii=POINT_RADIUS_M))


@mapper(PathMsg)
def _path(m: Mirror, ent, msg: PathMsg):
    if [n.lower() for n in msg.joint_names[:3]] == ["x", "y", "z"] and len(msg.waypoints):
        m.log(ent, rr.LineStrips3D([msg.waypoints[:, :3]]))
    m.scalar(child(ent, "length"), msg.length)
    m.scalar(child(ent, "tcp_length"), msg.tcp_length)
    m.scalar(child(ent, "planning_time_s"), msg.planning_time_s)
    m.scalar(child(ent, "waypoints"), len(msg.waypoints))


@mapper(HoleEstimate)
def _hole(m: Mirror, ent, msg: HoleEstimate):
    m.log(child(ent, "pose"), transform(msg.pose), rr.TransformAxes3D(AXIS_M))
    m.log(child(ent, "candidates"), rr.Points3D(msg.candidates, radii=MARKER_RADIUS_M,
                                                labels=[f"{r:.2f}" for r in msg.area_ratios.tolist()]))
    m.scalar(child(ent, "found"), float(msg.found))
    m.scalar(child(ent, "inliers"), msg.inliers)


@mapper(ObjectPose)
def _object_pose(m: Mirror, ent, msg: ObjectPose):
    m.log(ent, transform(msg.pose), rr.TransformAxes3D(AXIS_M))
    m.scalar(child(ent, "fitness"), msg.fitness)
    m.scalar(child(ent, "rmse"), msg.rmse)


@mapper(TaskState, text=True)
def _task(m: Mirror, ent, msg: TaskState):
    m.log(ent, rr.TextLog(f"{msg.state}: {msg.detail}" if msg.detail else msg.state, level=rr.TextLogLevel.INFO))
    m.scalar(child(ent, "progress"), msg.progress)


@mapper(SceneState)
def _scene(m: Mirror, ent, msg: SceneState):
    root = "/" + ent.split("/")[1] + "/scene"
    pos, quats = msg.positions, xyzw(msg.orientations)
    for i, body in enumerate(msg.body_names):
        m.log(child(root, body), rr.Transform3D(translation=pos[i], quaternion=rr.Quaternion(xyzw=quats[i])),
              rr.TransformAxes3D(AXIS_M))


@mapper(GripperState)
def _gripper(m: Mirror, ent, msg: GripperState):
    m.scalar(child(ent, "opening"), msg.opening)
    m.scalar(child(ent, "force"), msg.force)
    m.scalar(child(ent, "grasped"), float(msg.grasped))


@mapper(Contacts)
def _contacts(m: Mirror, ent, msg: Contacts):
    m.log(ent, rr.Points3D(msg.positions, labels=msg.pairs, radii=MARKER_RADIUS_M))


@scene_logger
def _cell_scene(rec, root: str, cell) -> None:
    from sim.rerun_scene import log_scene

    log_scene(rec, root, cell)
