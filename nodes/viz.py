"""Rerun mappings of the cell's messages (registered with the mirror by ``nodes``; see pbd.rerun_mirror).

Entity paths mirror the keys (``pbd/<cell>/<node>/<stream>`` -> ``/<cell>/<node>/<stream>``); a mapping may add
children below (``.../position/<joint>``). Quaternions arrive (w, x, y, z) and are handed to rerun as (x, y, z, w).
Axes are drawn only on the frames that matter (the base at ``/<cell>``, the TCP and flange poses of the robot, the
camera's optical frame, the task's own poses); the scene's bodies are posed without axes, and crowds of named
points show their names on hover only. The task's own messages are drawn by their families' modules
(``nodes.perception.viz``, ``nodes.planning.viz``, ``nodes.demonstration.viz``).

===================================  ==========================================================
PoseStamped, Pose                    Transform3D + TransformAxes3D (children live in the pose); a
                                     node's stream ``pose`` goes on the node's entity ``/<cell>/<node>``
                                     so that its other streams (clouds in its frame) sit in that frame;
                                     its ``child_frame_id`` is named once at ``.../frame``, and its pose
                                     remembered (Mirror.set_frame) so that messages in that frame (an
                                     object in the gripper) are placed
PoseArray                            Points3D (labels = names, shown for 3 or fewer, else on hover); a set
                                     with a ``wrist`` (the glove's fingertips) is drawn as a hand: a line
                                     strip from the wrist to each fingertip
TaskState                            TextLog (the task log; never thinned) + Scalars ``.../progress``
JointState, JointServo               Scalars per joint at ``.../position/<name>`` (the joints plot)
DepthImage (5 Hz)                    DepthImage, meter = 1 / depth_unit, one colour map over one fixed range
                                     (pbd.rerun_blueprint.DEPTH_RANGE_M) and its legend at ``/<cell>/legend/...``;
                                     every DEPTH_STRIDE-th pixel unless the mirror is full
CameraInfo (1 Hz)                    Pinhole (RDF optical frame, a small frustum in 3D; scaled as the image); a node's stream
                                     ``camera_info`` goes on the entity of the node's ``depth`` stream,
                                     ``/<cell>/<node>/depth``, so the depth image sits under its pinhole
PointCloud (2 Hz)                    Points3D (every POINTS_STRIDE-th point unless the mirror is full)
SceneState (30 Hz)                   Transform3D per body at ``/<cell>/scene/<body>`` (no axes)
GripperState                         Scalars ``.../opening`` (gripper plot), ``.../force``, ``.../grasped``;
                                     a line at ``.../events`` when it grasps or releases
RobotStatus                          TextLog, a line when anything but its counters changes
Contacts                             Points3D markers (pairs on hover); a line at ``.../events`` when the set
                                     of pairs changes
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

from pbd import rerun_blueprint as rb
from pbd.rerun_blueprint import GRIPPER, IMAGE, JOINTS, LOG, SIGNALS
from pbd.rerun_mirror import (AXIS_M, POINT_RADIUS_M, Mirror, child, mapper, named_points, scene_logger,
                              summary_line, transform, xyzw)
from schemas import (CameraInfo, Contacts, DepthImage, GripperState, JointServo, JointState, PointCloud, Pose,
                     PoseArray, PoseStamped, RobotStatus, SceneState, TaskState)

POINT_RGB = (110, 200, 255)  # colour of cloud points
CONTACT_RADIUS_M = 0.006  # radius of contact markers (m)
CONTACT_RGB = (255, 70, 70)
FRUSTUM_M = 0.12  # distance of the camera frustum's image plane from the optical centre, in 3D (m)
# the light mirror (not Mirror.full) also thins space: every DEPTH_STRIDE-th pixel of a depth image (its pinhole
# scaled to match) and every POINTS_STRIDE-th point of a cloud; the MCAP keeps them all
DEPTH_STRIDE = 2
POINTS_STRIDE = 4
FRAME_RGB = (230, 230, 230)  # the name of a frame drawn with axes (tcp, flange, the camera's optical frame)
HAND_RGB = (240, 200, 150)  # the operator's hand (glove): fingertips and the lines from the wrist
WRIST_NAMES = ("wrist", "hand", "palm")  # a point of one of these names is the root of a hand's fingertips


@mapper(Pose)
def _pose(m: Mirror, ent, msg: Pose):
    m.log(ent, transform(msg), rr.TransformAxes3D(AXIS_M))


def node_frame(ent: str) -> str:
    """Convention: a node's stream named ``pose`` is the pose of the node's own frame (a sensor's
    T_base_<sensor>), so it is logged on the node's entity ``/<cell>/<node>`` and every other stream of that
    node (a point cloud in the sensor frame, say) is drawn in place."""
    if ent.rsplit("/", 1)[-1] == "pose" and ent.count("/") == 3:
        return ent.rsplit("/", 1)[0]
    return ent


@mapper(PoseStamped, entity=node_frame)
def _pose_stamped(m: Mirror, ent, msg: PoseStamped):
    if msg.header.frame_id in ("", "base", "world"):
        m.set_frame(msg.child_frame_id, msg.pose.matrix())
    m.log(node_frame(ent), transform(msg.pose), rr.TransformAxes3D(AXIS_M))
    if msg.child_frame_id and m.changed(child(node_frame(ent), "frame"), msg.child_frame_id):  # its name, once
        m.log(child(node_frame(ent), "frame"), rr.Points3D([[0.0, 0.0, 0.0]], radii=0.001, colors=FRAME_RGB,
                                                         labels=[msg.child_frame_id], show_labels=True))


def hand_strips(names, positions) -> list | None:
    """A hand drawn from named points: one segment from the wrist (:data:`WRIST_NAMES`) to each other point
    (a fingertip); None if no point is a wrist."""
    lower = [n.lower() for n in names]
    root = next((i for i, n in enumerate(lower) if n in WRIST_NAMES), None)
    if root is None or len(names) < 2:
        return None
    return [[positions[root], positions[i]] for i in range(len(names)) if i != root]


def log_named_poses(m: Mirror, ent: str, names, positions) -> None:
    """Named points; a hand (wrist and fingertips) also gets its lines at ``<ent>/hand``."""
    strips = hand_strips(names, positions)
    if strips is None:
        m.log(ent, named_points(positions, names))
        return
    m.log(ent, named_points(positions, names, radius=0.006, colors=HAND_RGB))
    m.log(child(ent, "hand"), rr.LineStrips3D(strips, radii=0.002, colors=HAND_RGB))


@mapper(PoseArray)
def _pose_array(m: Mirror, ent, msg: PoseArray):
    log_named_poses(m, ent, msg.names, msg.positions)


@mapper(TaskState, text=True, views={LOG: ("",), SIGNALS: ("progress",)})
def _task(m: Mirror, ent, msg: TaskState):
    m.log(ent, rr.TextLog(f"{msg.state}: {msg.detail}" if msg.detail else msg.state, level=rr.TextLogLevel.INFO))
    m.scalar(child(ent, "progress"), msg.progress)


@mapper(JointState, JointServo, views={JOINTS: ("position",)})
def _joints(m: Mirror, ent, msg):
    m.scalars(child(ent, "position"), msg.name if isinstance(msg, JointState) else msg.joint_names, msg.position)


@mapper(DepthImage, views={IMAGE: ("",)}, rate_hz=5.0)
def _depth(m: Mirror, ent, msg: DepthImage):
    # one colour map over one fixed range for every frame, so that the legend (logged once) holds
    if m.once(ent):
        rb.log_depth_legend(m.rec, ent)
    s = 1 if m.full else DEPTH_STRIDE
    m.log(ent, rr.DepthImage(msg.data[::s, ::s], meter=1.0 / msg.depth_unit, colormap=rb.DEPTH_COLORMAP,
                             depth_range=rb.depth_range_units(msg.depth_unit)))


def image_of_info(ent: str) -> str:
    """Convention: a node's ``camera_info`` describes its ``depth`` stream, so the pinhole goes on that entity
    (the depth image then sits under it) and, like the image, below the node's entity that its ``pose``
    places: the camera frame of the pinhole is the node's (optical) frame."""
    if ent.rsplit("/", 1)[-1] == "camera_info" and ent.count("/") == 3:
        return child(ent.rsplit("/", 1)[0], "depth")
    return ent


@mapper(CameraInfo, entity=image_of_info, rate_hz=1.0)  # intrinsics: they rarely change
def _camera_info(m: Mirror, ent, msg: CameraInfo):
    s = 1 if m.full else DEPTH_STRIDE  # the image keeps pixels 0, s, 2s ...: its intrinsics scale by 1 / s
    m.log(image_of_info(ent), rr.Pinhole(focal_length=[msg.fx / s, msg.fy / s], principal_point=[msg.cx / s, msg.cy / s],
                                         width=-(-msg.width // s), height=-(-msg.height // s),
                                         camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=FRUSTUM_M))


@mapper(PointCloud, rate_hz=2.0)
def _cloud(m: Mirror, ent, msg: PointCloud):
    m.log(ent, rr.Points3D(msg.points[::1 if m.full else POINTS_STRIDE], radii=POINT_RADIUS_M, colors=POINT_RGB))


def scene_root(ent: str) -> str:
    return "/" + ent.split("/")[1] + "/scene"


@mapper(SceneState, entity=scene_root, rate_hz=30.0)  # the bodies move smoothly at 30 Hz on screen
def _scene(m: Mirror, ent, msg: SceneState):
    root = scene_root(ent)
    pos, quats = msg.positions, xyzw(msg.orientations)
    for i, body in enumerate(msg.body_names):
        m.log(child(root, body), rr.Transform3D(translation=pos[i], quaternion=rr.Quaternion(xyzw=quats[i])))


@mapper(GripperState, text=True, views={GRIPPER: ("opening",), SIGNALS: ("force", "grasped"), LOG: ("events",)})
def _gripper(m: Mirror, ent, msg: GripperState):
    m.scalar(child(ent, "opening"), msg.opening)
    m.scalar(child(ent, "force"), msg.force)
    m.scalar(child(ent, "grasped"), float(msg.grasped))
    first = m.last(child(ent, "events")) is None
    if m.changed(child(ent, "events"), (msg.grasped, msg.object)) and not (first and not msg.grasped):
        m.log(child(ent, "events"), rr.TextLog(f"grasped {msg.object or '(unknown)'}" if msg.grasped else "released",
                                               level=rr.TextLogLevel.INFO))


@mapper(RobotStatus, text=True, views={LOG: ("",)})
def _status(m: Mirror, ent, msg: RobotStatus):
    # published at a steady rate, read as events: a line when anything but the counters changes
    if m.changed(ent, (msg.mode, msg.stopped, msg.reason, msg.last_command, msg.accepted, msg.detail)):
        m.log(ent, rr.TextLog(summary_line(msg), level=rr.TextLogLevel.WARN if msg.stopped or not msg.accepted
                              else rr.TextLogLevel.INFO))


@mapper(Contacts, text=True, views={LOG: ("events",)})
def _contacts(m: Mirror, ent, msg: Contacts):
    # markers where the contacts are (pairs on hover), and a line in the task log when the set of pairs changes
    m.log(ent, rr.Points3D(msg.positions, labels=list(msg.pairs), radii=CONTACT_RADIUS_M, colors=CONTACT_RGB,
                           show_labels=False))
    pairs = frozenset(msg.pairs)
    before = m.last(child(ent, "events"), frozenset())
    if m.changed(child(ent, "events"), pairs):
        gained, lost = sorted(pairs - before), sorted(before - pairs)
        m.log(child(ent, "events"), rr.TextLog(
            " ".join([f"+{p}" for p in gained] + [f"-{p}" for p in lost]) or "no contacts",
            level=rr.TextLogLevel.DEBUG))


@scene_logger
def _cell_scene(rec, root: str, cell) -> None:
    from sim.rerun_scene import log_scene

    log_scene(rec, root, cell)
