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

from .core import F32, F64, U16, message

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


@message("pbd.PoseArray", 1)
class PoseArray:
    """Named poses in ``header.frame_id``: positions (k,3) m, orientations (k,4) wxyz."""

    header: Header = _h()
    names: list[str] = _dc.field(default_factory=list)
    positions: F64("k", 3) = _arr(0, 3)
    orientations: F64("k", 4) = _arr(0, 4)

    def __validate__(self):
        if len(self.names) != len(self.positions):
            return f"names has {len(self.names)} entries but positions has {len(self.positions)}"
        return _unit_quats(self.orientations)


@message("pbd.JointState", 1)
class JointState:
    """Joint positions (rad or m), velocities (rad/s or m/s), efforts (N*m or N)."""

    header: Header = _h()
    name: list[str] = _dc.field(default_factory=list)
    position: F64("n") = _arr(0)
    velocity: F64("n") = _arr(0)
    effort: F64("n") = _arr(0)

    def __validate__(self):
        if len(self.name) != len(self.position):
            return f"name has {len(self.name)} entries but position has {len(self.position)}"


@message("pbd.JointTrajectory", 1)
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
        if self.positions.shape[1] != len(self.joint_names):
            return f"positions has {self.positions.shape[1]} columns but {len(self.joint_names)} joint_names"
        if len(self.times) > 1 and not np.all(np.diff(self.times) > 0):
            return "times must be strictly increasing"


@message("pbd.JointServo", 1)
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


@message("pbd.GloveImu", 1)
class GloveImu:
    """Orientation of each glove IMU (Cobra: 16 hand IMUs + forearm + upper arm)
    as quaternions (k, 4) wxyz in the glove's inertial frame, with names."""

    header: Header = _h()
    sensor_names: list[str] = _dc.field(default_factory=list)
    orientations: F64("k", 4) = _arr(0, 4)

    def __validate__(self):
        if len(self.sensor_names) != len(self.orientations):
            return "sensor_names and orientations differ in length"
        return _unit_quats(self.orientations)


@message("pbd.TrackerFrame", 1)
class TrackerFrame:
    """One frame of the magnetic tracker (Liberty): pose of each sensor in the
    transmitter frame ``header.frame_id``; positions (k,3) m, orientations wxyz."""

    header: Header = _h()
    sensor_names: list[str] = _dc.field(default_factory=list)
    positions: F64("k", 3) = _arr(0, 3)
    orientations: F64("k", 4) = _arr(0, 4)

    def __validate__(self):
        if len(self.sensor_names) != len(self.positions):
            return "sensor_names and positions differ in length"
        return _unit_quats(self.orientations)


@message("pbd.HandJoints", 1)
class HandJoints:
    """Human arm-hand joint angles (rad) after fusion."""

    header: Header = _h()
    name: list[str] = _dc.field(default_factory=list)
    position: F64("n") = _arr(0)

    def __validate__(self):
        if len(self.name) != len(self.position):
            return "name and position differ in length"


@message("pbd.Path", 1)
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


@message("pbd.HoleEstimate", 1)
class HoleEstimate:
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


@message("pbd.ObjectPose", 1)
class ObjectPose:
    """Pose of ``object`` in ``header.frame_id`` (the gripper frame), with ICP
    fitness (0..1) and inlier RMSE (m)."""

    header: Header = _h()
    object: str = ""
    pose: Pose = _dc.field(default_factory=Pose)
    fitness: float = 0.0
    rmse: float = 0.0
    tracking: bool = False


@message("pbd.TaskState", 1)
class TaskState:
    """The master's state machine: ``state`` name, ``detail`` text, progress 0..1."""

    header: Header = _h()
    state: str = ""
    detail: str = ""
    progress: float = 0.0


@message("pbd.Scalar", 1)
class Scalar:
    """One named, stamped value with its unit (e.g. the carrier disk angle, rad)."""

    header: Header = _h()
    value: float = 0.0
    unit: str = ""


@message("pbd.SceneState", 1)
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


@message("pbd.Contacts", 1)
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


@message("pbd.StreamStats", 1)
class StreamStats:
    """Counters of one stream of a node; ``direction`` is "in" or "out"."""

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


@message("pbd.Diagnostics", 1)
class Diagnostics:
    """A node's health: level 0 ok, 1 warn, 2 error; per-stream counters;
    over the last reporting period: handler latency percentiles (s) and the
    time inputs waited in the node's queues (s); late ticks skipped in total."""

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


@message("pbd.Ack", 1)
class Ack:
    """Pacing (pbd/pacing.py): paced node ``node`` has handled its paced inputs up to sim time ``handled_ns``
    (outputs published) and published up to ``out_ns`` (-1: nothing yet); ``header.stamp_ns`` = handled_ns.
    Sent by the engine on ``pbd/<cell>/<node>/pace/ack`` after a handled batch, never by node logic."""

    header: Header = _h()
    node: str = ""
    handled_ns: int = -1
    out_ns: int = -1


@message("pbd.StreamRate", 1)
class StreamRate:
    """Rates of one stream of a node since it started: ``declared_hz`` (0: none declared), achieved
    ``sim_hz`` (messages per second of sim time, from the stamps) and ``wall_hz``; ``count``, ``dropped``
    (inputs: by a `latest` queue); ``paced`` (an output a paced node reads, or a paced node's input);
    ``short``: a paced stream below 95 % of its declared rate in sim time, or an unpaced input that dropped
    more than the threshold."""

    name: str = ""
    direction: str = "out"
    key: str = ""
    declared_hz: float = 0.0
    sim_hz: float = 0.0
    wall_hz: float = 0.0
    count: int = 0
    dropped: int = 0
    paced: bool = False
    short: bool = False


@message("pbd.RateReport", 1)
class RateReport:
    """A node's honest rates (published with its diagnostics on ``pbd/<cell>/<node>/rates``): its streams,
    the sim time and wall time it has seen (``sim_s``, ``wall_s``) and their ratio ``rtf``; ``degraded``: the
    run fell short (a paced node dropped from the wait set, a short stream); ``notes`` says why."""

    header: Header = _h()
    node: str = ""
    sim_s: float = 0.0
    wall_s: float = 0.0
    rtf: float = 0.0
    streams: list[StreamRate] = _dc.field(default_factory=list)
    degraded: bool = False
    notes: str = ""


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
