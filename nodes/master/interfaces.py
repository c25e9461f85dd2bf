"""What the master assumes of the nodes around it, as small adapter types (plain dataclasses, no bus).

The master's logic (:mod:`nodes.master.machine`) consumes and produces these; the shell converts them from and to
messages. Where the other branches already define a message the adapter reads it by field name
(:meth:`DemoView.from_message` reads ``pbd.Demonstration/1``); where they do not yet (the global planner's plan
request/result and the local replanner's request/result: the planning branch has the algorithms but no messages
yet), these dataclasses ARE the interface the master needs, for the integrator to turn into messages:

* global planner: ``PlanRequest`` (kind "segment": segment a demonstration; "optimise": RRT* on its
  non-functional parts; "move": a free path from ``q_start`` to ``q_goal``) -> ``PlanResult`` with the same
  ``request_id``.
* local replanner: ``ReplanRequest`` (the running trajectory, the observation time, the grasp-corrected TCP goal
  above the estimated hole) -> ``ReplanResult`` (a trajectory whose ``start_ns`` lies inside the running one: the
  sim splices it, see ``JointTrajectory``).

Frames: 4x4 transforms ``T_<to>_<from>`` in the base frame, m and rad; quaternions (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas import JointTrajectory

PLAN_KINDS = ("segment", "optimise", "move")


def pose_matrix(pose) -> np.ndarray:
    """A ``pbd.Pose`` (or a 4x4 array) as a 4x4 transform."""
    if isinstance(pose, np.ndarray) and pose.shape == (4, 4):
        return pose.astype(float)
    return pose.matrix()


@dataclass(frozen=True)
class GripperEventView:
    """A gripper event: ``time_s`` (s, relative to the path's start), ``action`` "open" | "close", ``opening`` (m)."""

    time_s: float
    action: str
    opening: float = 0.0


@dataclass
class DemoView:
    """A demonstration as the master uses it (the fields of ``pbd.Demonstration/1`` of the demonstration branch).

    times (m,) s; positions (m, n) rad of ``joint_names``; tcp_positions (m, 3) m; gripper_events in time order;
    T_base_grasp / T_base_release: the TCP at the grasp / release; T_base_target: the object at the release (the
    demonstrated target of Algorithm 1); teach_time_s (s); object_path_length (m)."""

    method: str
    joint_names: list[str]
    times: np.ndarray
    positions: np.ndarray
    tcp_positions: np.ndarray
    gripper_events: list[GripperEventView]
    T_base_grasp: np.ndarray
    T_base_release: np.ndarray
    T_base_target: np.ndarray
    teach_time_s: float = 0.0
    object_path_length: float = 0.0
    subject: str = ""
    object: str = ""
    target: str = ""
    stamp_ns: int = 0
    message: object = None  # the pbd.Demonstration it was read from (passed on to the planner as is)

    @classmethod
    def from_message(cls, msg) -> "DemoView":
        """From a ``pbd.Demonstration/1`` (read by field name)."""
        return cls(method=msg.method, joint_names=list(msg.joint_names), times=np.asarray(msg.times, float),
                   positions=np.asarray(msg.positions, float), tcp_positions=np.asarray(msg.tcp_positions, float),
                   gripper_events=[GripperEventView(float(e.time_s), e.action, float(e.opening))
                                   for e in msg.gripper_events],
                   T_base_grasp=pose_matrix(msg.grasp_pose), T_base_release=pose_matrix(msg.release_pose),
                   T_base_target=pose_matrix(msg.target_pose), teach_time_s=float(msg.teach_time_s),
                   object_path_length=float(msg.object_path_length), subject=msg.subject, object=msg.object,
                   target=msg.target, stamp_ns=int(msg.header.stamp_ns), message=msg)

    def problems(self) -> list[str]:
        """What makes this demonstration unusable for a skill (empty: fine)."""
        out = []
        m = len(self.times)
        if m < 2:
            out.append(f"demonstration has {m} samples, need >= 2")
        if self.positions.shape != (m, len(self.joint_names)):
            out.append(f"positions {self.positions.shape} do not match {m} samples x {len(self.joint_names)} joints")
        acts = [e.action for e in self.gripper_events]
        if "close" not in acts or "open" not in acts[acts.index("close") + 1:]:
            out.append(f"demonstration needs a gripper close (grasp) followed by an open (release), has {acts}")
        return out

    @property
    def t_close(self) -> float:
        return next(e.time_s for e in self.gripper_events if e.action == "close")

    @property
    def t_open(self) -> float:
        tc = self.t_close
        return next(e.time_s for e in self.gripper_events if e.action == "open" and e.time_s > tc)


@dataclass(frozen=True)
class SegmentView:
    """Samples ``start`` .. ``end`` (inclusive) of the demonstration; ``functional`` parts are kept as shown."""

    kind: str
    start: int
    end: int
    functional: bool
    holding: bool = False


@dataclass
class PlanRequest:
    """To the global planner. ``kind``: segment | optimise | move. ``demonstration`` (segment, optimise),
    ``segments`` (optimise: the segmentation to use), ``q_start`` / ``q_goal`` (move) rad."""

    request_id: str
    kind: str
    stamp_ns: int
    demonstration: DemoView | None = None
    segments: list[SegmentView] = field(default_factory=list)
    q_start: np.ndarray | None = None
    q_goal: np.ndarray | None = None


@dataclass
class PlanResult:
    """From the global planner, same ``request_id``. ``trajectory`` (optimise, move): the time-parameterised
    path (``times`` relative); ``events``: the demonstration's gripper events re-timed onto it (optimise);
    ``demo_tcp_length`` / ``tcp_length`` (m): Table I's user and optimised trajectory; ``planning_time_s``;
    ``params``: the planner parameters used (stored in the skill)."""

    request_id: str
    kind: str
    success: bool
    reason: str = ""
    segments: list[SegmentView] = field(default_factory=list)
    trajectory: JointTrajectory | None = None
    events: list[GripperEventView] = field(default_factory=list)
    demo_tcp_length: float = 0.0
    tcp_length: float = 0.0
    planning_time_s: float = 0.0
    params: dict = field(default_factory=dict)


@dataclass
class ReplanRequest:
    """To the local replanner: replan the tail of ``running`` (the trajectory executing, absolute ``start_ns``)
    from about ``t_observ_ns`` + its look-ahead to ``T_base_tcp_goal`` (the grasp-corrected TCP pose above the
    estimated hole ``T_base_hole``); ``q_goal_hint`` (rad): the old goal (the running path's end), to seed the
    IK of the new one (``LocalReplanner.replan``'s ``q_goal_old``)."""

    request_id: str
    stamp_ns: int
    t_observ_ns: int
    running: JointTrajectory
    T_base_tcp_goal: np.ndarray
    T_base_hole: np.ndarray
    q_goal_hint: np.ndarray | None = None


@dataclass
class ReplanResult:
    """From the local replanner, same ``request_id``: ``trajectory`` to splice (``start_ns`` inside the running
    one), ``plan_s`` the wall time it took (figures only)."""

    request_id: str
    success: bool
    reason: str = ""
    trajectory: JointTrajectory | None = None
    plan_s: float = 0.0


# ---------------------------------------------------------------- adapters <-> messages (by field name)
# The planning branch's messages are not there yet; these map an adapter to a message class with fields of the
# same names (4x4 transforms <-> pbd.Pose, ``stamp_ns`` -> header, nested views <-> nested messages), so that
# messages named like the adapters need no further code. Fields the message lacks are dropped, fields the adapter
# lacks keep the message's default.

import dataclasses as _dc  # noqa: E402


def _is_T(v) -> bool:
    return isinstance(v, np.ndarray) and v.shape == (4, 4)


def to_message(obj, cls):
    """Message ``cls`` from adapter ``obj`` (see above)."""
    from schemas import Header, Pose

    names = [n for n, _ in cls.__msg_fields__]
    kw = {}
    for n in names:
        if n == "header" and hasattr(obj, "stamp_ns"):
            kw[n] = Header(stamp_ns=int(obj.stamp_ns), frame_id="base")
        elif hasattr(obj, n):
            v = getattr(obj, n)
            if v is None:
                continue
            if _is_T(v):
                v = Pose.from_matrix(v)
            elif isinstance(v, DemoView):
                v = v.message if v.message is not None else v
            kw[n] = v
    return cls(**kw)


def from_message(msg, cls):
    """Adapter ``cls`` (a dataclass of this module) from message ``msg`` (see above)."""
    kw = {}
    for f in _dc.fields(cls):
        if not hasattr(msg, f.name):
            continue
        v = getattr(msg, f.name)
        if f.name.startswith("T_") and hasattr(v, "matrix"):
            v = v.matrix()
        elif f.name == "segments":
            v = [SegmentView(s.kind, int(s.start), int(s.end), bool(s.functional), bool(getattr(s, "holding", False)))
                 for s in v]
        elif f.name == "events":
            v = [GripperEventView(float(e.time_s), e.action, float(getattr(e, "opening", 0.0))) for e in v]
        kw[f.name] = v
    return cls(**kw)
