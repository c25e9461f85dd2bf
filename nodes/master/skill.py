"""A skill: what teaching once produces and every later cycle runs.

A skill holds the demonstration (joint path, gripper events), the optimised trajectory (the global planner's
per-segment trajectories chained, a rest at the grasp; its segments by sample range, the gripper events at their
ends: :func:`nodes.master.interfaces.chain`), the taught hole, the grasp and target
frames, the figures of the teaching (teaching time, demonstrated and optimised TCP path length) and the
parameters used. On disk it is one JSON file (readable, diffable) with a format name and version and a SHA-256 of
its content, so a damaged or hand-edited file is refused with a clear error rather than run.

Frames are stored as ``[x, y, z, qw, qx, qy, qz]`` (m, quaternion w, x, y, z); arrays as nested lists; units SI.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field

import numpy as np

from schemas.geometry import mat_to_quat, quat_to_mat

from .interfaces import DemoView, GripperEventView, SegmentView

FORMAT = "pbd.skill"
VERSION = 1


class SkillError(ValueError):
    """A skill file that cannot be used: the text names the file, the key and what is wrong."""


@dataclass
class Skill:
    """See the module docstring. ``T_base_hole_taught``: the hole estimate at teaching time (None if there was
    none); ``params``: the parameters used (master, planner), by name."""

    name: str
    method: str
    demonstration: DemoView
    segments: list[SegmentView]
    joint_names: list[str]
    times: np.ndarray  # (k,) s, the optimised trajectory, relative
    positions: np.ndarray  # (k, n) rad
    events: list[GripperEventView]  # gripper events on the optimised trajectory (s)
    T_base_grasp: np.ndarray  # TCP at the grasp
    T_base_target: np.ndarray  # object at the release (demonstrated target)
    T_base_hole_taught: np.ndarray | None = None
    teach_time_s: float = 0.0
    demo_tcp_length: float = 0.0
    tcp_length: float = 0.0
    planning_time_s: float = 0.0
    params: dict = field(default_factory=dict)
    velocities: np.ndarray | None = None  # (k, n) rad/s, the planner's timing (None: the robot interpolates)

    def __post_init__(self):
        problems = validate_arrays(self)
        if problems:
            raise SkillError("skill: " + "; ".join(problems))

    @property
    def t_close(self) -> float:
        return next(e.time_s for e in self.events if e.action == "close")

    @property
    def t_open(self) -> float:
        tc = self.t_close
        return next(e.time_s for e in self.events if e.action == "open" and e.time_s > tc)


def validate_arrays(s: Skill) -> list[str]:
    out = []
    k, n = len(s.times), len(s.joint_names)
    if k < 2 or s.positions.shape != (k, n):
        out.append(f"trajectory: times ({k},) and positions {s.positions.shape} must be (k >= 2,) and (k, {n})")
    elif s.velocities is not None and np.shape(s.velocities) != s.positions.shape:
        out.append(f"trajectory: velocities {np.shape(s.velocities)} must match positions {s.positions.shape}")
    elif not (np.all(np.isfinite(s.times)) and np.all(np.isfinite(s.positions))
              and (s.velocities is None or np.all(np.isfinite(s.velocities)))):
        out.append("trajectory: times and positions must be finite")
    elif abs(s.times[0]) > 1e-12 or not np.all(np.diff(s.times) > 0):
        out.append("trajectory: times must start at 0 and increase strictly")
    acts = [e.action for e in s.events]
    if "close" not in acts or "open" not in acts[acts.index("close") + 1:]:
        out.append(f"events: need a close (grasp) then an open (release), got {acts}")
    elif not all(0.0 <= e.time_s <= s.times[-1] for e in s.events):
        out.append(f"events: times must lie within the trajectory [0, {s.times[-1]:.3f}] s")
    for nm in ("T_base_grasp", "T_base_target", "T_base_hole_taught"):
        T = getattr(s, nm)
        if T is None and nm == "T_base_hole_taught":
            continue
        T = np.asarray(T)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3),
                                                                                atol=1e-6):
            out.append(f"{nm}: must be a finite rigid 4x4 transform")
    return out


# ---------------------------------------------------------------- JSON form

def _pose7(T) -> list[float]:
    T = np.asarray(T, float)
    return [float(v) for v in np.r_[T[:3, 3], mat_to_quat(T[:3, :3])]]


def _T(v, key: str) -> np.ndarray:
    a = np.asarray(v, float)
    if a.shape != (7,) or not np.all(np.isfinite(a)):
        raise SkillError(f"{key}: expected [x, y, z, qw, qx, qy, qz] (7 finite numbers), got {v!r:.80}")
    q = a[3:]
    if abs(np.linalg.norm(q) - 1.0) > 1e-6:
        raise SkillError(f"{key}: quaternion (w, x, y, z) must have unit norm, got {np.linalg.norm(q):.6g}")
    T = np.eye(4)
    T[:3, :3] = quat_to_mat(q)
    T[:3, 3] = a[:3]
    return T


def to_dict(s: Skill) -> dict:
    d = s.demonstration
    body = {
        "name": s.name, "method": s.method, "joint_names": list(s.joint_names),
        "trajectory": {"times": s.times.tolist(), "positions": s.positions.tolist(),
                       "velocities": None if s.velocities is None else s.velocities.tolist()},
        "events": [{"time_s": e.time_s, "action": e.action, "opening": e.opening} for e in s.events],
        "segments": [{"kind": g.kind, "start": g.start, "end": g.end, "functional": g.functional,
                      "holding": g.holding} for g in s.segments],
        "frames": {"T_base_grasp": _pose7(s.T_base_grasp), "T_base_target": _pose7(s.T_base_target),
                   "T_base_hole_taught": None if s.T_base_hole_taught is None else _pose7(s.T_base_hole_taught)},
        "figures": {"teach_time_s": s.teach_time_s, "demo_tcp_length_m": s.demo_tcp_length,
                    "tcp_length_m": s.tcp_length, "planning_time_s": s.planning_time_s},
        "params": s.params,
        "demonstration": {
            "method": d.method, "subject": d.subject, "object": d.object, "target": d.target,
            "joint_names": list(d.joint_names), "times": d.times.tolist(), "positions": d.positions.tolist(),
            "tcp_positions": d.tcp_positions.tolist(),
            "gripper_events": [{"time_s": e.time_s, "action": e.action, "opening": e.opening}
                               for e in d.gripper_events],
            "T_base_grasp": _pose7(d.T_base_grasp), "T_base_release": _pose7(d.T_base_release),
            "T_base_target": _pose7(d.T_base_target), "teach_time_s": d.teach_time_s,
            "object_path_length_m": d.object_path_length, "stamp_ns": d.stamp_ns,
        },
    }
    return {"format": FORMAT, "version": VERSION, "sha256": _digest(body), "skill": body}


def _digest(body: dict) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _get(d: dict, key: str, typ, where: str):
    if not isinstance(d, dict) or key not in d:
        raise SkillError(f"{where}{key}: missing")
    v = d[key]
    if typ is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, typ) or (typ is float and not math.isfinite(v)):
        raise SkillError(f"{where}{key}: expected {getattr(typ, '__name__', typ)}, got {type(v).__name__}")
    return v


def _arr(v, key: str, ndim: int) -> np.ndarray:
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise SkillError(f"{key}: not a numeric array") from None
    if a.ndim != ndim or not np.all(np.isfinite(a)):
        raise SkillError(f"{key}: expected a finite {ndim}-d array, got shape {a.shape}")
    return a


def _events(v, key: str) -> list[GripperEventView]:
    if not isinstance(v, list):
        raise SkillError(f"{key}: expected a list")
    out = []
    for i, e in enumerate(v):
        w = f"{key}[{i}]."
        a = _get(e, "action", str, w)
        if a not in ("open", "close"):
            raise SkillError(f"{w}action: must be open or close, got {a!r}")
        out.append(GripperEventView(_get(e, "time_s", float, w), a, _get(e, "opening", float, w)))
    return out


def from_dict(doc: dict, where: str = "skill") -> Skill:
    """A skill from its JSON form; SkillError names the key of the first problem."""
    if not isinstance(doc, dict):
        raise SkillError(f"{where}: not a skill file (top level is {type(doc).__name__}, expected an object)")
    fmt = doc.get("format")
    if fmt != FORMAT:
        raise SkillError(f"{where}: not a skill file (format {fmt!r}, expected {FORMAT!r})")
    ver = doc.get("version")
    if ver != VERSION:
        raise SkillError(f"{where}: skill format version {ver!r} is not supported (this pbd reads {VERSION})")
    body = doc.get("skill")
    if not isinstance(body, dict):
        raise SkillError(f"{where}: 'skill' section missing")
    if doc.get("sha256") != _digest(body):
        raise SkillError(f"{where}: content does not match its sha256 (the file is damaged or was edited by hand)")
    w = f"{where}: "
    try:
        tr, fr, fg, dm = (_get(body, k, dict, w) for k in ("trajectory", "frames", "figures", "demonstration"))
        segs = []
        for i, g in enumerate(_get(body, "segments", list, w)):
            ww = f"{w}segments[{i}]."
            segs.append(SegmentView(_get(g, "kind", str, ww), _get(g, "start", int, ww), _get(g, "end", int, ww),
                                    _get(g, "functional", bool, ww), _get(g, "holding", bool, ww)))
        hole = fr.get("T_base_hole_taught")
        demo = DemoView(
            method=_get(dm, "method", str, w + "demonstration."),
            joint_names=list(_get(dm, "joint_names", list, w + "demonstration.")),
            times=_arr(dm.get("times"), w + "demonstration.times", 1),
            positions=_arr(dm.get("positions"), w + "demonstration.positions", 2),
            tcp_positions=_arr(dm.get("tcp_positions"), w + "demonstration.tcp_positions", 2),
            gripper_events=_events(dm.get("gripper_events"), w + "demonstration.gripper_events"),
            T_base_grasp=_T(dm.get("T_base_grasp"), w + "demonstration.T_base_grasp"),
            T_base_release=_T(dm.get("T_base_release"), w + "demonstration.T_base_release"),
            T_base_target=_T(dm.get("T_base_target"), w + "demonstration.T_base_target"),
            teach_time_s=_get(dm, "teach_time_s", float, w + "demonstration."),
            object_path_length=_get(dm, "object_path_length_m", float, w + "demonstration."),
            subject=_get(dm, "subject", str, w + "demonstration."),
            object=_get(dm, "object", str, w + "demonstration."),
            target=_get(dm, "target", str, w + "demonstration."),
            stamp_ns=_get(dm, "stamp_ns", int, w + "demonstration."),
            T_base_hole=None if hole is None else _T(hole, w + "frames.T_base_hole_taught"))
        return Skill(
            name=_get(body, "name", str, w), method=_get(body, "method", str, w), demonstration=demo, segments=segs,
            joint_names=list(_get(body, "joint_names", list, w)),
            times=_arr(tr.get("times"), w + "trajectory.times", 1),
            positions=_arr(tr.get("positions"), w + "trajectory.positions", 2),
            velocities=None if tr.get("velocities") is None else _arr(tr.get("velocities"),
                                                                         w + "trajectory.velocities", 2),
            events=_events(body.get("events"), w + "events"),
            T_base_grasp=_T(fr.get("T_base_grasp"), w + "frames.T_base_grasp"),
            T_base_target=_T(fr.get("T_base_target"), w + "frames.T_base_target"),
            T_base_hole_taught=None if hole is None else _T(hole, w + "frames.T_base_hole_taught"),
            teach_time_s=_get(fg, "teach_time_s", float, w + "figures."),
            demo_tcp_length=_get(fg, "demo_tcp_length_m", float, w + "figures."),
            tcp_length=_get(fg, "tcp_length_m", float, w + "figures."),
            planning_time_s=_get(fg, "planning_time_s", float, w + "figures."),
            params=_get(body, "params", dict, w))
    except SkillError as e:
        if str(e).startswith(where):
            raise
        raise SkillError(f"{where}: {e}") from None


def save(skill: Skill, path) -> None:
    """Write ``skill`` to ``path`` (JSON), atomically (a temporary file renamed over it)."""
    import os

    text = json.dumps(to_dict(skill), indent=1, sort_keys=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text + "\n")
    os.replace(tmp, path)


def load(path) -> Skill:
    """Read a skill file; SkillError (naming the file and the key) if it is missing, damaged or invalid."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise SkillError(f"{path}: cannot read skill file: {e.strerror}") from None
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SkillError(f"{path}: not a valid skill file (JSON error: {e})") from None
    return from_dict(doc, where=str(path))
