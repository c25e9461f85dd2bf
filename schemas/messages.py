"""The message set of pbd's streams (DESIGN.md, "Streams").

Units are SI (m, rad, s, N, N*m). Quaternions are (w, x, y, z), unit norm.
Every message starts with a :class:`Header`: ``stamp_ns`` is *simulation* time
in nanoseconds, ``seq`` a per-stream sequence number set by the runtime when it
publishes, ``frame_id`` the frame the message's geometry is expressed in.
A dimension letter in an array shape (``"n"``) must agree across the fields of
one message (e.g. joint names, positions and velocities).
"""

from __future__ import annotations

import dataclasses as _dc

import numpy as np

from .core import F32, F64, U8, U16, legacy, message, same_len

_QTOL = 1e-3


def _unit_quat(q, what="orientation"):
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q  # plain floats: np.linalg.norm is slow on 4 values
    n = (w * w + x * x + y * y + z * z) ** 0.5
    if abs(n - 1.0) > _QTOL:
        return f"{what}: quaternion (w, x, y, z) must have unit norm, got {n:.6g}"
    return None


def _unit_quats(qs, what="orientations"):
    if len(qs) == 0:
        return None
    n = np.linalg.norm(qs, axis=-1)
    bad = np.abs(n - 1.0) > _QTOL
    if bad.any():
        i = int(np.argmax(bad))
        return f"{what}[{i}]: quaternion (w, x, y, z) must have unit norm, got {float(n[i]):.6g}"
    return None


@message("pbd.Header", 1)
class Header:
    """Stamp (sim time, ns), per-stream sequence number, frame id."""

    stamp_ns: int = 0
    seq: int = 0
    frame_id: str = ""


def _h():
    return _dc.field(default_factory=Header)


def _arr(*shape, dtype=np.float64):
    return _dc.field(default_factory=lambda: np.zeros(shape, dtype))


@message("pbd.Pose", 1)
class Pose:
    """A rigid transform: position (m) and orientation quaternion (w, x, y, z)."""

    position: F64(3) = _arr(3)
    orientation: F64(4) = _dc.field(default_factory=lambda: np.array([1.0, 0, 0, 0]))

    def __validate__(self):
        return _unit_quat(self.orientation)

    @staticmethod
    def from_matrix(T) -> "Pose":
        from .geometry import mat_to_quat

        T = np.asarray(T, float)
        return Pose(position=T[:3, 3].copy(), orientation=mat_to_quat(T[:3, :3]))

    def matrix(self) -> np.ndarray:
        from .geometry import quat_to_mat

        T = np.eye(4)
        T[:3, :3] = quat_to_mat(self.orientation)
        T[:3, 3] = self.position
        return T


@message("pbd.PoseStamped", 1)
class PoseStamped:
    """Pose of ``child_frame_id`` expressed in ``header.frame_id`` (T_frame_child)."""

    header: Header = _h()
    child_frame_id: str = ""
    pose: Pose = _dc.field(default_factory=Pose)


@message("pbd.PoseArray", 1, rules=(same_len("names", "positions"),))
class PoseArray:
    """Named poses in ``header.frame_id``: positions (k,3) m, orientations (k,4) wxyz."""

    header: Header = _h()
    names: list[str] = _dc.field(default_factory=list)
    positions: F64("k", 3) = _arr(0, 3)
    orientations: F64("k", 4) = _arr(0, 4)

    def __validate__(self):
        return _unit_quats(self.orientations)


@message("pbd.JointState", 1, rules=(same_len("name", "position"),))
class JointState:
    """Joint positions (rad or m), velocities (rad/s or m/s), efforts (N*m or N)."""

    header: Header = _h()
    name: list[str] = _dc.field(default_factory=list)
    position: F64("n") = _arr(0)
    velocity: F64("n") = _arr(0)
    effort: F64("n") = _arr(0)


@message("pbd.JointTrajectory", 1, rules=(same_len("joint_names", "positions[1]"),))
class JointTrajectory:
    """A time-parameterized joint trajectory.

    ``times`` (s) are relative to ``start_ns`` (sim time, ns; 0 = on receipt)
    and strictly increasing from 0. ``positions`` (m points x n joints, rad);
    ``velocities`` optional, same shape (rad/s). When ``start_ns`` falls inside
    the running trajectory, this one replaces its tail from that time.
    """

    header: Header = _h()
    joint_names: list[str] = _dc.field(default_factory=list)
    start_ns: int = 0
    times: F64("m") = _arr(0)
    positions: F64("m", "n") = _arr(0, 0)
    velocities: F64("m", "n") | None = None

    def __validate__(self):
        if len(self.times) > 1 and not np.all(np.diff(self.times) > 0):
            return "times must be strictly increasing"


@message("pbd.JointServo", 1, rules=(same_len("joint_names", "position"),))
class JointServo:
    """A streamed joint position target (rad) for teleoperation."""

    header: Header = _h()
    joint_names: list[str] = _dc.field(default_factory=list)
    position: F64("n") = _arr(0)


@message("pbd.Jog", 1)
class Jog:
    """A Cartesian jog step (pendant): twist (vx, vy, vz m/s, wx, wy, wz rad/s)
    in ``frame`` ("tool" or "base"), applied for ``duration_s`` (s)."""

    header: Header = _h()
    frame: str = "tool"
    twist: F64(6) = _arr(6)
    duration_s: float = 0.0

    def __validate__(self):
        if self.frame not in ("tool", "base"):
            return f"frame must be 'tool' or 'base', got {self.frame!r}"
        if self.duration_s < 0:
            return "duration_s must be >= 0"


@message("pbd.FreeDrive", 1)
class FreeDrive:
    """Free-drive (kinesthetic teaching): gravity compensated, moved by an
    external wrench (fx, fy, fz N, tx, ty, tz N*m) applied at the TCP,
    with components in ``header.frame_id`` ("base" or "tool")."""

    header: Header = _h()
    enabled: bool = False
    wrench: F64(6) = _arr(6)


@message("pbd.GripperCommand", 1)
class GripperCommand:
    """Gripper command: action "open" | "close" | "position"; ``position`` is the
    finger opening (m) for "position"; ``force`` the grip force limit (N)."""

    header: Header = _h()
    action: str = "open"
    position: float = 0.0
    force: float = 20.0

    def __validate__(self):
        if self.action not in ("open", "close", "position"):
            return f"action must be open, close or position, got {self.action!r}"
        if self.position < 0 or self.force < 0:
            return "position and force must be >= 0"


@message("pbd.GripperState", 1)
class GripperState:
    """Finger opening (m), grip force (N), whether an object is held and which."""

    header: Header = _h()
    opening: float = 0.0
    force: float = 0.0
    grasped: bool = False
    object: str = ""


@message("pbd.EndEffectorTarget", 1)
class EndEffectorTarget:
    """Target pose of the tool centre point in ``header.frame_id`` plus the
    desired gripper opening (m)."""

    header: Header = _h()
    pose: Pose = _dc.field(default_factory=Pose)
    gripper_opening: float = 0.0


@message("pbd.DepthImage", 1)
class DepthImage:
    """Depth image: ``data`` (h, w) uint16 counts of ``depth_unit`` metres along
    the optical axis; 0 means invalid. Frame: the camera optical frame
    (z forward, x right, y down)."""

    header: Header = _h()
    depth_unit: float = 0.001
    data: U16("h", "w") = _dc.field(default_factory=lambda: np.zeros((0, 0), np.uint16))


@message("pbd.CameraInfo", 1)
class CameraInfo:
    """Pinhole intrinsics (pixels) of an image stream; distortion coefficients
    for ``distortion_model`` ("none" if rectified)."""

    header: Header = _h()
    width: int = 0
    height: int = 0
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    distortion_model: str = "none"
    distortion: F64(None) = _arr(0)


@message("pbd.PointCloud", 1)
class PointCloud:
    """Points (N, 3) float32, metres, in ``header.frame_id``."""

    header: Header = _h()
    points: F32(None, 3) = _dc.field(default_factory=lambda: np.zeros((0, 3), np.float32))


@legacy("pbd.GloveImu", 1, rules=(same_len("sensor_names", "orientations"),))
class GloveImuV1:
    """Orientation of each glove IMU (Cobra: 16 hand IMUs + forearm + upper arm)
    as quaternions (k, 4) wxyz in the glove's inertial frame, with names."""

    header: Header = _h()
    sensor_names: list[str] = _dc.field(default_factory=list)
    orientations: F64("k", 4) = _arr(0, 4)

    def __validate__(self):
        return _unit_quats(self.orientations)


def _glove_from_v1(m: GloveImuV1) -> "GloveImu":
    return GloveImu(header=m.header, sensor_names=m.sensor_names, orientations=m.orientations)  # all valid


@message("pbd.GloveImu", 2, rules=(same_len("sensor_names", "orientations"), same_len("sensor_names", "valid")),
         supersedes=((GloveImuV1, _glove_from_v1),))
class GloveImu:
    """Orientation of each glove IMU (Cobra: 16 hand IMUs + forearm + upper arm)
    as quaternions (k, 4) wxyz in the glove's inertial frame, with names.
    v2: ``valid`` (k,) per sensor, nonzero = a fresh reading, 0 = a dropout (the
    orientation is the last good one, held); None = all valid."""

    header: Header = _h()
    sensor_names: list[str] = _dc.field(default_factory=list)
    orientations: F64("k", 4) = _arr(0, 4)
    valid: U8("k") | None = None

    def __validate__(self):
        return _unit_quats(self.orientations)


@legacy("pbd.TrackerFrame", 1, rules=(same_len("sensor_names", "positions"),))
class TrackerFrameV1:
    """One frame of the magnetic tracker (Liberty): pose of each sensor in the
    transmitter frame ``header.frame_id``; positions (k,3) m, orientations wxyz."""

    header: Header = _h()
    sensor_names: list[str] = _dc.field(default_factory=list)
    positions: F64("k", 3) = _arr(0, 3)
    orientations: F64("k", 4) = _arr(0, 4)

    def __validate__(self):
        return _unit_quats(self.orientations)


def _tracker_from_v1(m: TrackerFrameV1) -> "TrackerFrame":
    return TrackerFrame(header=m.header, sensor_names=m.sensor_names, positions=m.positions,
                        orientations=m.orientations)  # all valid


@message("pbd.TrackerFrame", 2, rules=(same_len("sensor_names", "positions"), same_len("sensor_names", "orientations"),
                                        same_len("sensor_names", "valid")),
         supersedes=((TrackerFrameV1, _tracker_from_v1),))
class TrackerFrame:
    """One frame of the magnetic tracker (Liberty): pose of each sensor in the
    transmitter frame ``header.frame_id``; positions (k,3) m, orientations wxyz.
    v2: ``valid`` (k,) per sensor, nonzero = a fresh measurement, 0 = a dropout
    (the pose is the last good one, held); None = all valid."""

    header: Header = _h()
    sensor_names: list[str] = _dc.field(default_factory=list)
    positions: F64("k", 3) = _arr(0, 3)
    orientations: F64("k", 4) = _arr(0, 4)
    valid: U8("k") | None = None

    def __validate__(self):
        return _unit_quats(self.orientations)


@message("pbd.HandJoints", 1, rules=(same_len("name", "position"),))
class HandJoints:
    """Human arm-hand joint angles (rad) after fusion."""

    header: Header = _h()
    name: list[str] = _dc.field(default_factory=list)
    position: F64("n") = _arr(0)



DEMONSTRATION_METHODS = ("kinesthetic", "teleoperation", "pendant")


@message("pbd.GripperEvent", 1)
class GripperEvent:
    """A gripper command of a demonstration: ``time_s`` (s, relative to the
    demonstration's first sample), ``action`` "open" | "close", and the
    commanded ``opening`` (m)."""

    time_s: float = 0.0
    action: str = "close"
    opening: float = 0.0

    def __validate__(self):
        if self.action not in ("open", "close"):
            return f"action must be open or close, got {self.action!r}"


@message("pbd.Demonstration", 1)
class Demonstration:
    """One demonstration of the peg-in-hole task, whatever the method.

    ``method`` kinesthetic | teleoperation | pendant, ``subject`` who taught.
    The path: ``times`` (m,) s from the first sample, strictly increasing;
    ``positions`` (m, n) rad the arm joints ``joint_names``; ``tcp_positions``
    (m, 3) m and ``tcp_orientations`` (m, 4) wxyz the TCP in ``header.frame_id``
    (base); ``object_positions`` (m, 3) m the held object's centre (the TCP path
    plus the grasp offset while held, the object's resting place otherwise).
    ``gripper_events`` in time order. ``grasp_pose`` the TCP at the grasp,
    ``release_pose`` the TCP at the release, ``target_pose`` the object at the
    release (the demonstrated target, T_base_target of Algorithm 1).
    ``grasp_time_s`` / ``release_time_s`` (s, relative), ``teach_time_s`` their
    difference (Table I), ``object_path_length`` (m) the object's path from
    grasp to release; ``object`` the object's name, ``target`` the hole's."""

    header: Header = _h()
    method: str = "kinesthetic"
    subject: str = ""
    joint_names: list[str] = _dc.field(default_factory=list)
    times: F64("m") = _arr(0)
    positions: F64("m", "n") = _arr(0, 0)
    tcp_positions: F64("m", 3) = _arr(0, 3)
    tcp_orientations: F64("m", 4) = _arr(0, 4)
    object_positions: F64("m", 3) = _arr(0, 3)
    gripper_events: list[GripperEvent] = _dc.field(default_factory=list)
    grasp_pose: Pose = _dc.field(default_factory=Pose)
    release_pose: Pose = _dc.field(default_factory=Pose)
    target_pose: Pose = _dc.field(default_factory=Pose)
    grasp_time_s: float = 0.0
    release_time_s: float = 0.0
    teach_time_s: float = 0.0
    object_path_length: float = 0.0
    object: str = ""
    target: str = ""

    def __validate__(self):
        if self.method not in DEMONSTRATION_METHODS:
            return f"method must be one of {DEMONSTRATION_METHODS}, got {self.method!r}"
        if self.positions.shape[1] != len(self.joint_names):
            return f"positions has {self.positions.shape[1]} columns but {len(self.joint_names)} joint_names"
        if len(self.times) > 1 and not np.all(np.diff(self.times) > 0):
            return "times must be strictly increasing"
        if self.release_time_s < self.grasp_time_s:
            return "release_time_s must not precede grasp_time_s"
        if any(b.time_s < a.time_s for a, b in zip(self.gripper_events, self.gripper_events[1:])):
            return "gripper_events must be in time order"
        return _unit_quats(self.tcp_orientations, "tcp_orientations")


@message("pbd.Path", 1, rules=(same_len("joint_names", "waypoints[1]"),))
class Path:
    """A geometric path: waypoints (m, n) in joint space (rad) for ``joint_names``;
    ``length`` its length (rad, joint space), ``tcp_length`` the TCP's path
    length (m), ``planner`` and ``planning_time_s`` (s) how it was made."""

    header: Header = _h()
    joint_names: list[str] = _dc.field(default_factory=list)
    waypoints: F64(None, "n") = _arr(0, 0)
    length: float = 0.0
    tcp_length: float = 0.0
    planner: str = ""
    planning_time_s: float = 0.0


@legacy("pbd.HoleEstimate", 1)
class HoleEstimateV1:
    """Estimated hole pose in ``header.frame_id`` (z along the hole axis);
    ``found`` false means the demonstrated target was kept; ``candidates`` the
    centroids (k,3) m of the polygons considered and their area ratios."""

    header: Header = _h()
    found: bool = False
    pose: Pose = _dc.field(default_factory=Pose)
    candidates: F64("k", 3) = _arr(0, 3)
    area_ratios: F64("k") = _arr(0)
    inliers: int = 0
    message: str = ""


def _hole_from_v1(h: HoleEstimateV1) -> "HoleEstimate":
    """A version 1 estimate: no covariance was stated (identity, m^2: 'unknown'), one view when found."""
    return HoleEstimate(**{f.name: getattr(h, f.name) for f in _dc.fields(HoleEstimateV1)},
                        views=1 if h.found else 0)


@legacy("pbd.ObjectPose", 1)
class ObjectPoseV1:
    """Pose of ``object`` in ``header.frame_id`` (the gripper frame), with ICP
    fitness (0..1) and inlier RMSE (m)."""

    header: Header = _h()
    object: str = ""
    pose: Pose = _dc.field(default_factory=Pose)
    fitness: float = 0.0
    rmse: float = 0.0
    tracking: bool = False


def _object_pose_from_v1(o: ObjectPoseV1) -> "ObjectPose":
    return ObjectPose(**{f.name: getattr(o, f.name) for f in _dc.fields(ObjectPoseV1)},
                      mode="icp" if o.tracking else "lost")


@message("pbd.HoleEstimate", 2, supersedes=((HoleEstimateV1, _hole_from_v1),))
class HoleEstimate:
    """Estimated hole pose in ``header.frame_id`` (z along the hole axis, the
    fitted plane's normal); ``found`` false means the demonstrated target was
    kept, ``reason`` then says why ("empty_crop", "no_plane", "no_contour");
    ``candidates`` the centroids (k,3) m of the polygons considered and their
    area ratios; ``inliers`` plane inliers. Version 2 adds ``reason``,
    ``covariance`` (3x3 position covariance, m^2, of the published estimate),
    ``views`` (views fused into it; 1 for a single view, 0 when not found)
    and ``fused`` (the pose is the fusion of successive views)."""

    header: Header = _h()
    found: bool = False
    pose: Pose = _dc.field(default_factory=Pose)
    candidates: F64("k", 3) = _arr(0, 3)
    area_ratios: F64("k") = _arr(0)
    inliers: int = 0
    message: str = ""
    reason: str = ""
    covariance: F64(3, 3) = _dc.field(default_factory=lambda: np.eye(3))
    views: int = 0
    fused: bool = False

    def __validate__(self):
        if self.views < 0:
            return "views must be >= 0"


@message("pbd.ObjectPose", 2, supersedes=((ObjectPoseV1, _object_pose_from_v1),))
class ObjectPose:
    """Pose of ``object`` in ``header.frame_id`` (the gripper frame, ``tcp``),
    with ICP fitness (0..1) and inlier RMSE (m); ``tracking`` false: no pose
    this frame (``pose`` is then the last good one, or identity). Version 2
    adds ``mode`` ("icp", "global", "lost", "no_points") and ``points`` (the
    observed object points used)."""

    header: Header = _h()
    object: str = ""
    pose: Pose = _dc.field(default_factory=Pose)
    fitness: float = 0.0
    rmse: float = 0.0
    tracking: bool = False
    mode: str = ""
    points: int = 0


@message("pbd.OccupancyGrid", 1)
class OccupancyGrid:
    """Occupied voxels of the obstacle map in ``header.frame_id`` (base):
    ``centers`` (n, 3) float32 m of cubes of side ``voxel_size`` m, ``hits``
    (n,) how many views saw each, ``views`` views merged."""

    header: Header = _h()
    voxel_size: float = 0.01
    centers: F32("n", 3) = _dc.field(default_factory=lambda: np.zeros((0, 3), np.float32))
    hits: U16("n") = _dc.field(default_factory=lambda: np.zeros(0, np.uint16))
    views: int = 0

    def __validate__(self):
        if not self.voxel_size > 0:
            return "voxel_size must be > 0"


TASK_COMMANDS = ("teach", "optimise", "execute", "run", "abort", "status", "reset")


@message("pbd.TaskCommand", 1)
class TaskCommand:
    """A command to the master's state machine.

    ``command``: teach | optimise | execute | run | abort | status | reset. ``method`` (teach): kinesthetic |
    teleoperation | pendant. ``skill`` (run): the skill file to load ("" = the skill in hand). ``cycles`` (run,
    execute): how many polishing cycles, >= 1. ``auto`` (teach): go on to execute once the skill is ready.
    ``id``: the sender's tag, echoed in ``TaskState.command_id``; ``reason``: why (abort), for the record."""

    header: Header = _h()
    command: str = "status"
    method: str = ""
    skill: str = ""
    cycles: int = 1
    auto: bool = False
    id: str = ""
    reason: str = ""

    def __validate__(self):
        if self.command not in TASK_COMMANDS:
            return f"command must be one of {TASK_COMMANDS}, got {self.command!r}"
        if self.cycles < 1:
            return f"cycles must be >= 1, got {self.cycles}"


@legacy("pbd.TaskState", 1)
class TaskStateV1:
    """The master's state machine: ``state`` name, ``detail`` text, progress 0..1."""

    header: Header = _h()
    state: str = ""
    detail: str = ""
    progress: float = 0.0


def _task_state_from_v1(t: TaskStateV1) -> "TaskState":
    return TaskState(**{f.name: getattr(t, f.name) for f in _dc.fields(TaskStateV1)})


@message("pbd.TaskState", 2, supersedes=((TaskStateV1, _task_state_from_v1),))
class TaskState:
    """The master's state machine, published on every transition (and on a status command).

    ``state``: idle | teach | segment | optimise | ready | execute | observe_hole | replan | align | verify |
    release | done | failed. ``previous``: the state it left. ``phase``: the user-facing phase (teaching,
    optimising, executing, verifying, finished, idle) for progress lines. ``reason``: why the transition happened
    (on failed: what failed). ``detail``: free text; ``progress`` 0..1 within the run. ``cycle`` / ``cycles``:
    the polishing cycle (1-based) of a run. ``command_id``: the id of the command that started the run.
    v2 (from v1: state, detail, progress): previous, phase, reason, cycle, cycles, command_id."""

    header: Header = _h()
    state: str = ""
    previous: str = ""
    phase: str = ""
    reason: str = ""
    detail: str = ""
    progress: float = 0.0
    cycle: int = 0
    cycles: int = 0
    command_id: str = ""


@message("pbd.Enable", 1)
class Enable:
    """Switch a node's work on or off (the master runs the camera and perception only in the phases that need
    them). ``node``: the instance name it is meant for (a node ignores the others); ``enabled``; ``mode``: what
    to do when on (e.g. the teaching method for the demonstration nodes, "" = the node's default);
    ``reason``: why, for the record."""

    header: Header = _h()
    node: str = ""
    enabled: bool = False
    mode: str = ""
    reason: str = ""


@message("pbd.Scalar", 1)
class Scalar:
    """One named, stamped value with its unit (e.g. the carrier disk angle, rad)."""

    header: Header = _h()
    value: float = 0.0
    unit: str = ""


@message("pbd.SceneState", 1, rules=(same_len("body_names", "positions"),))
class SceneState:
    """Compact full-scene state for renderers: the sim's generalized positions
    ``qpos`` and the world poses of all movable bodies. ``cell`` identifies the
    cell description (parameters and seed) the qpos belongs to; a renderer built
    from another description must refuse it."""

    header: Header = _h()
    cell: str = ""
    qpos: F64(None) = _arr(0)
    body_names: list[str] = _dc.field(default_factory=list)
    positions: F64("k", 3) = _arr(0, 3)
    orientations: F64("k", 4) = _arr(0, 4)


@message("pbd.Contacts", 1, rules=(same_len("pairs", "forces"),))
class Contacts:
    """Active contacts: body pairs "a|b", normal force (N), world position (m)."""

    header: Header = _h()
    pairs: list[str] = _dc.field(default_factory=list)
    forces: F64("k") = _arr(0)
    positions: F64("k", 3) = _arr(0, 3)


@message("pbd.Stop", 1)
class Stop:
    """Stop the robot in place (hold the measured position), saying why."""

    header: Header = _h()
    reason: str = ""


@message("pbd.RobotStatus", 1)
class RobotStatus:
    """The sim robot's mode ("hold", "trajectory", "servo", "jog", "freedrive",
    "stopped"), why it last stopped, and the result of the last command."""

    header: Header = _h()
    mode: str = ""
    stopped: bool = False
    reason: str = ""
    last_command: str = ""
    accepted: bool = True
    detail: str = ""
    commands_accepted: int = 0
    commands_rejected: int = 0


@legacy("pbd.StreamStats", 1)
class StreamStatsV1:
    """Counters of one stream of a node (version 1, before ``queued``)."""

    name: str = ""
    direction: str = "in"
    key: str = ""
    received: int = 0
    published: int = 0
    dropped: int = 0
    rejected: int = 0
    gaps: int = 0
    stale: bool = False


@legacy("pbd.Diagnostics", 1)
class DiagnosticsV1:
    """A node's health (version 1: before the queue delays and skipped ticks)."""

    header: Header = _h()
    node: str = ""
    level: int = 0
    message: str = ""
    uptime_s: float = 0.0
    streams: list[StreamStatsV1] = _dc.field(default_factory=list)
    latency_p50_s: float = 0.0
    latency_p99_s: float = 0.0
    latency_max_s: float = 0.0


def _stats_from_v1(s: StreamStatsV1) -> "StreamStats":
    return StreamStats(**{f.name: getattr(s, f.name) for f in _dc.fields(StreamStatsV1)})


def _diagnostics_from_v1(d: DiagnosticsV1) -> "Diagnostics":
    kw = {f.name: getattr(d, f.name) for f in _dc.fields(DiagnosticsV1)}
    kw["streams"] = [_stats_from_v1(s) for s in d.streams]
    return Diagnostics(**kw)


@message("pbd.StreamStats", 2, supersedes=((StreamStatsV1, _stats_from_v1),))
class StreamStats:
    """Counters of one stream of a node; ``direction`` is "in" or "out"; ``queued``: messages waiting
    in the input's queue (version 2 added it)."""

    name: str = ""
    direction: str = "in"
    key: str = ""
    received: int = 0
    published: int = 0
    dropped: int = 0
    rejected: int = 0
    gaps: int = 0
    stale: bool = False
    queued: int = 0


@message("pbd.Diagnostics", 2, supersedes=((DiagnosticsV1, _diagnostics_from_v1),))
class Diagnostics:
    """A node's health: level 0 ok, 1 warn, 2 error; per-stream counters;
    over the last reporting period: handler latency percentiles (s) and the
    time inputs waited in the node's queues (s); late ticks skipped in total (version 2 added the
    queue delays, ``ticks_skipped`` and ``streams[].queued``; version 1 payloads decode with them 0)."""

    header: Header = _h()
    node: str = ""
    level: int = 0
    message: str = ""
    uptime_s: float = 0.0
    streams: list[StreamStats] = _dc.field(default_factory=list)
    latency_p50_s: float = 0.0
    latency_p99_s: float = 0.0
    latency_max_s: float = 0.0
    queue_delay_p99_s: float = 0.0
    queue_delay_max_s: float = 0.0
    ticks_skipped: int = 0


@message("pbd.Log", 1)
class Log:
    """A log line: level 10 debug, 20 info, 30 warning, 40 error."""

    header: Header = _h()
    node: str = ""
    level: int = 20
    text: str = ""


@message("pbd.Bytes", 1)
class Bytes:
    """Opaque payload (benchmarks and tests)."""

    header: Header = _h()
    data: bytes = b""
    sent_wall_ns: int = 0


@message("pbd.PlanRequest", 1)
class PlanRequest:
    """A global planning request, answered by a ``pbd.PlanResult`` with the same ``request_id``.

    Either a demonstration (``times`` (m,) s from its start, ``positions`` (m, n) rad for ``joint_names``, the
    gripper's close / open events ``t_close`` / ``t_open`` (s, same clock), the TCP at the grasp ``grasp_pose``
    and at the target ``target_pose``, the demonstrated hole ``hole_pose``, the held sample ``held_object`` at
    ``object_in_tcp`` (its pose in the TCP frame), the gripper opening before the grasp / on the sample (m)),
    or, with ``times`` empty, a plain query from ``start`` to ``goal`` (rad) holding ``held_object`` if named.
    ``planner``: "" for the node's default, else one of rrtstar, rrtconnect, informed_rrtstar, bitstar,
    aorrtc. ``obstacles`` (k, 3) m: occupied voxel centres in ``header.frame_id`` (base) of size ``voxel_size``.
    """

    header: Header = _h()
    request_id: str = ""
    planner: str = ""
    seed: int = 0
    joint_names: list[str] = _dc.field(default_factory=list)
    times: F64("m") = _arr(0)
    positions: F64("m", "n") = _arr(0, 0)
    t_close: float = 0.0
    t_open: float = 0.0
    grasp_pose: Pose = _dc.field(default_factory=Pose)
    target_pose: Pose = _dc.field(default_factory=Pose)
    hole_pose: Pose = _dc.field(default_factory=Pose)
    held_object: str = ""
    object_in_tcp: Pose = _dc.field(default_factory=Pose)
    opening_free: float = 0.05
    opening_grasp: float = 0.0341
    start: F64(None) = _arr(0)
    goal: F64(None) = _arr(0)
    obstacles: F32(None, 3) = _dc.field(default_factory=lambda: np.zeros((0, 3), np.float32))
    voxel_size: float = 0.0

    def __validate__(self):
        if not self.request_id:
            return "request_id must not be empty"
        if len(self.times) == 0 and (len(self.start) != 6 or len(self.goal) != 6):
            return "a request without a demonstration needs start and goal with 6 joint values"
        if len(self.times) and self.positions.shape[1] != len(self.joint_names):
            return f"positions has {self.positions.shape[1]} columns but {len(self.joint_names)} joint_names"
        if len(self.obstacles) and not self.voxel_size > 0:
            return "obstacles need a voxel_size > 0"


@message("pbd.PlanResult", 1)
class PlanResult:
    """The answer to the ``pbd.PlanRequest`` with ``request_id``: ``success`` or the ``reason`` it failed (then
    nothing is to be executed). ``path``: the whole joint path (the demonstration with its non-functional parts
    re-planned); per segment (``segment_kinds``, ``segment_functional``) its time-parameterised trajectory in
    ``trajectories`` (each from rest to rest, to be sent one after the other around the gripper events);
    ``demo_tcp_length`` / ``path.tcp_length`` (m), ``exec_time_s`` (s). ``target_pose``, ``hole_pose``,
    ``held_object``, ``object_in_tcp`` and ``opening_grasp`` are the request's, for the local replanner."""

    header: Header = _h()
    request_id: str = ""
    success: bool = False
    reason: str = ""
    path: Path = _dc.field(default_factory=Path)
    segment_kinds: list[str] = _dc.field(default_factory=list)
    segment_functional: list[bool] = _dc.field(default_factory=list)
    trajectories: list[JointTrajectory] = _dc.field(default_factory=list)
    demo_tcp_length: float = 0.0
    exec_time_s: float = 0.0
    target_pose: Pose = _dc.field(default_factory=Pose)
    hole_pose: Pose = _dc.field(default_factory=Pose)
    held_object: str = ""
    object_in_tcp: Pose = _dc.field(default_factory=Pose)
    opening_grasp: float = 0.0

    def __validate__(self):
        if len(self.segment_kinds) != len(self.segment_functional) or (
                self.trajectories and len(self.trajectories) != len(self.segment_kinds)):
            return "segment_kinds, segment_functional and trajectories differ in length"


@message("pbd.ReplanResult", 1)
class ReplanResult:
    """What the local replanner did for one hole estimate (``request_id``: the estimate's stamp): ``success``
    or the ``reason``; the tail starts at sim time ``start_ns`` at ``q_start`` (rad) and ends at ``q_goal``;
    ``ball_center`` (rad) / ``ball_radius`` (rad): Fig. 5's ball; ``fallback``: the global planner or the
    stop-and-go tail was used; ``plan_time_s``: wall time of the search (s, a figure only)."""

    header: Header = _h()
    request_id: str = ""
    success: bool = False
    reason: str = ""
    start_ns: int = 0
    q_start: F64(None) = _arr(0)
    q_goal: F64(None) = _arr(0)
    ball_center: F64(None) = _arr(0)
    ball_radius: float = 0.0
    fallback: bool = False
    plan_time_s: float = 0.0
