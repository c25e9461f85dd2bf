"""The master's view of a demonstration, and its conversions to the planners' messages.

The planners speak the real messages (``pbd.PlanRequest/1`` -> ``pbd.PlanResult/1`` from the global planner,
``pbd.ReplanResult/1`` plus a spliced ``JointTrajectory`` tail from the local replanner): the machine builds and
reads them directly (:func:`plan_request`, :func:`query_request`, :func:`skill_plan`). A demonstration is held as a
:class:`DemoView` (:meth:`DemoView.from_message` reads ``pbd.Demonstration/1``; the skill file keeps it, with the
taught hole); :class:`SegmentView` is a segment of the optimised trajectory as the skill keeps it (the planner's
``segment_kinds`` / ``segment_functional``, with sample indices).

Frames: 4x4 transforms ``T_<to>_<from>`` in the base frame, m and rad; quaternions (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas import Header, JointTrajectory, PlanRequest, PlanResult, Pose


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
    T_base_hole: np.ndarray | None = None  # the hole the sample was put in (the shell finds it; None: unknown)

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
                   target=msg.target, stamp_ns=int(msg.header.stamp_ns))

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

    @property
    def T_tcp_object(self) -> np.ndarray:
        """The held sample in the TCP frame, as demonstrated (object and TCP at the release)."""
        return np.linalg.solve(self.T_base_release, self.T_base_target)

    @property
    def opening_free(self) -> float:
        """The gripper opening before the grasp (m): the release's (the open event), 0 when not stated."""
        return next(e.opening for e in self.gripper_events if e.action == "open")

    @property
    def opening_grasp(self) -> float:
        """The gripper opening on the sample (m), from the close event."""
        return next(e.opening for e in self.gripper_events if e.action == "close")


@dataclass(frozen=True)
class SegmentView:
    """Samples ``start`` .. ``end`` (inclusive) of the demonstration; ``functional`` parts are kept as shown."""

    kind: str
    start: int
    end: int
    functional: bool
    holding: bool = False


def plan_request(demo: DemoView, request_id: str, stamp_ns: int, seed: int = 0, planner: str = "") -> PlanRequest:
    """The global planner's request to optimise ``demo`` (paper IV.C): the joint path, the gripper events, the TCP
    at the grasp and at the release (the target), the demonstrated hole (``demo.T_base_hole``, else the object's
    target pose), the held sample and its pose in the TCP."""
    T_hole = demo.T_base_hole if demo.T_base_hole is not None else demo.T_base_target
    free = demo.opening_free  # the close event's opening is the commanded one, not the opening on the sample
    return PlanRequest(header=Header(stamp_ns=int(stamp_ns), frame_id="base"), request_id=request_id,
                       planner=planner, seed=seed, joint_names=list(demo.joint_names), times=demo.times.copy(),
                       positions=demo.positions.copy(), t_close=demo.t_close, t_open=demo.t_open,
                       grasp_pose=Pose.from_matrix(demo.T_base_grasp),
                       target_pose=Pose.from_matrix(demo.T_base_release), hole_pose=Pose.from_matrix(T_hole),
                       held_object=demo.object, object_in_tcp=Pose.from_matrix(demo.T_tcp_object),
                       **({"opening_free": free} if free > 0 else {}))


def query_request(request_id: str, stamp_ns: int, q_start, q_goal, seed: int = 0) -> PlanRequest:
    """A free path from ``q_start`` to ``q_goal`` (rad), nothing held (the way back to the start)."""
    return PlanRequest(header=Header(stamp_ns=int(stamp_ns), frame_id="base"), request_id=request_id, seed=seed,
                       start=np.asarray(q_start, float), goal=np.asarray(q_goal, float))


def chain(res: PlanResult, dwell_s: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[SegmentView],
                                                               dict]:
    """The planner's per-segment trajectories (each from rest to rest) as one trajectory: ``times`` (k,) s,
    ``positions`` (k, n) rad, ``velocities`` (k, n) rad/s (the planner's: the robot's interpolation must be the one
    the planner timed, or its limits do not hold; None when a segment has none), the segments with their
    sample ranges, and the end time of each segment kind. After a segment whose kind is in ``dwell_s`` the robot
    rests that long (s) (e.g. while the gripper closes)."""
    if not res.trajectories:
        raise ValueError("the plan has no trajectories")
    ts, ps, vs, segs, ends = [], [], [], [], {}
    t0, n, rest = 0.0, 0, 0.0
    for kind, functional, tr in zip(res.segment_kinds, res.segment_functional, res.trajectories):
        t, p = np.asarray(tr.times, float) - float(tr.times[0]), np.asarray(tr.positions, float)
        v = np.asarray(tr.velocities, float) if tr.velocities is not None else np.full_like(p, np.nan)
        if ps:
            if not np.allclose(p[0], ps[-1][-1], atol=1e-9):
                raise ValueError(f"segment {kind} does not start where the one before it ends")
            if rest > 0:  # the robot rests: the join point again, later
                t = t + t0 + rest
            else:  # joined: the shared point once
                t, p, v = t[1:] + t0, p[1:], v[1:]
        start = n if (not ps or rest > 0) else n - 1
        ts.append(t)
        ps.append(p)
        vs.append(v)
        n += len(t)
        t0 = float(t[-1]) if len(t) else t0
        segs.append(SegmentView(kind, start, n - 1, bool(functional),
                                kind in ("grasp_retreat", "transport", "alignment_insertion")))
        ends[kind] = t0
        rest = float(dwell_s.get(kind, 0.0))
    vel = np.vstack(vs)
    return np.concatenate(ts), np.vstack(ps), None if np.isnan(vel).any() else vel, segs, ends


def skill_plan(skill, stamp_ns: int, transport_extra=None) -> PlanResult:
    """The plan of a skill as the local replanner takes it (``plan`` input): its transport (whose end is the old
    goal), the taught hole, the held sample; rebuilt from the skill's segments (a skill loaded from a file has
    no planner answer to resend). ``transport_extra``: ``(times (k,) s after the transport's end, positions (k, n)
    rad, velocities (k, n) rad/s)`` appended to the transport (the master's observation legs, ending where the
    transport ends)."""
    segs = skill.segments
    trs = []
    for g in segs:
        t = skill.times[g.start:g.end + 1]
        t, P = t - t[0], skill.positions[g.start:g.end + 1].copy()
        V = None if skill.velocities is None else skill.velocities[g.start:g.end + 1].copy()
        if g.kind == "transport" and transport_extra is not None:
            te, Pe, Ve = transport_extra
            t, P = np.r_[t, t[-1] + np.asarray(te, float)], np.vstack([P, Pe])
            V = None if V is None else np.vstack([V, Ve])
        trs.append(JointTrajectory(header=Header(stamp_ns=int(stamp_ns), frame_id="base"),
                                   joint_names=list(skill.joint_names), times=t, positions=P, velocities=V))
    d = skill.demonstration
    T_hole = skill.T_base_hole_taught if skill.T_base_hole_taught is not None else skill.T_base_target
    return PlanResult(header=Header(stamp_ns=int(stamp_ns), frame_id="base"), request_id=f"skill:{skill.name}",
                      success=True, segment_kinds=[g.kind for g in segs],
                      segment_functional=[g.functional for g in segs], trajectories=trs,
                      demo_tcp_length=skill.demo_tcp_length, target_pose=Pose.from_matrix(d.T_base_release),
                      hole_pose=Pose.from_matrix(T_hole), held_object=d.object,
                      object_in_tcp=Pose.from_matrix(d.T_tcp_object), opening_grasp=d.opening_grasp)
