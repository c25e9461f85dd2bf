"""Rerun mappings of the planning family's messages (registered with the mirror by ``nodes``).

How the paper draws them (Fig. 5, Fig. 6): each path as a line strip of the TCP, the demonstrated one orange, the
optimised global one blue, the locally replanned tail green; the points A (where the global path starts, the
grasp), B (where the local replanning starts) and C (the insertion point) labelled; for a replanned tail, the
ball of Fig. 5 it was searched in (centre O halfway between B and C, radius |B - C|), as a wireframe.

A path in joint space is drawn through the cell's kinematics (the mirror's cell; the TCP of each waypoint); a
Cartesian one (first joints x, y, z) as it is. Without a cell a joint-space path has nothing to draw in 3D: it
says so once in the task log, and its scalars are still plotted.

Which path is which comes from ``Path.planner`` or the stream's node: "demo..." is demonstrated, "local..." (or
the ``local_replanner`` node) is a replanned tail, anything else global.

===================================  ==========================================================
Path                                 LineStrips3D of the TCP, Points3D ``.../points`` (A or B, and C),
                                     Ellipsoids3D ``.../ball`` for a replanned tail; Scalars ``.../length``,
                                     ``.../tcp_length``, ``.../planning_time_s``, ``.../waypoints``
JointTrajectory                      LineStrips3D of the TCP (a command: also a line in the task log)
===================================  ==========================================================
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from pbd.rerun_blueprint import LOG, SIGNALS
from pbd.rerun_mirror import Mirror, child, mapper, summary_line
from schemas import JointTrajectory, Path

DEMO_RGB, GLOBAL_RGB, LOCAL_RGB, TRAJ_RGB = (255, 150, 40), (70, 140, 255), (60, 220, 90), (180, 180, 220)
BALL_RGBA = (60, 220, 90, 60)  # faint: the space searched, not an obstacle
PATH_RADIUS_M = 0.002


def path_kind(ent: str, planner: str) -> str:
    """"demonstration", "local" or "global" (see the module docstring)."""
    p = planner.lower()
    if p.startswith("demo") or "/demonstration" in ent:
        return "demonstration"
    if p.startswith("local") or "/local_replanner/" in ent + "/":
        return "local"
    return "global"


def _kinematics(m: Mirror):
    """The cell's kinematics, built once per mirror (None without a cell)."""
    if "planning.kinematics" not in m.cache:
        kin = None
        if m.cell is not None:
            from sim.kinematics import Kinematics

            kin = Kinematics(m.cell)
        m.cache["planning.kinematics"] = kin
    return m.cache["planning.kinematics"]


def tcp_positions(m: Mirror, joint_names, q: np.ndarray) -> np.ndarray | None:
    """(k, 3) TCP positions of waypoints ``q`` (k, n): Cartesian if the first joints are x, y, z, else through the
    cell's kinematics (joints reordered to the arm's); None if they cannot be drawn."""
    names = [n.lower() for n in joint_names]
    if names[:3] == ["x", "y", "z"]:
        return np.asarray(q[:, :3], float)
    kin = _kinematics(m)
    if kin is None or not len(q):
        return None
    try:
        idx = [list(joint_names).index(j) for j in m.cell.arm_joint_names]
    except ValueError:  # not the arm's joints
        return None
    return np.array([kin.T_base_tcp(row)[:3, 3] for row in np.asarray(q, float)[:, idx]])


def fig5_ball(start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, float]:
    """The local replanning space of Fig. 5: centre O = (start + goal) / 2, radius r = |start - goal|."""
    return (start + goal) / 2.0, float(np.linalg.norm(start - goal))


def _cannot_draw(m: Mirror, ent: str, what: str) -> None:
    if m.once(child(ent, "undrawn")):
        m.log(child(ent, "message"), rr.TextLog(f"{what}: joint-space path without the cell's kinematics: "
                                                "not drawn in 3D", level=rr.TextLogLevel.DEBUG))


@mapper(Path, views={SIGNALS: ("length", "tcp_length", "planning_time_s", "waypoints"), LOG: ("message",)})
def _path(m: Mirror, ent, msg: Path):
    tcp = tcp_positions(m, msg.joint_names, msg.waypoints) if msg.waypoints.size else None
    if tcp is None and msg.waypoints.size:
        _cannot_draw(m, ent, msg.planner or "path")
    if tcp is not None and len(tcp):
        kind = path_kind(ent, msg.planner)
        rgb = {"demonstration": DEMO_RGB, "local": LOCAL_RGB}.get(kind, GLOBAL_RGB)
        m.log(ent, rr.LineStrips3D([tcp], radii=PATH_RADIUS_M, colors=rgb))
        first = "B" if kind == "local" else "A"
        m.log(child(ent, "points"), rr.Points3D([tcp[0], tcp[-1]], radii=0.006, colors=rgb,
                                                labels=[first, "C"], show_labels=True))
        if kind == "local":
            o, r = fig5_ball(tcp[0], tcp[-1])
            m.log(child(ent, "ball"), rr.Ellipsoids3D(centers=[o], half_sizes=[[r, r, r]], colors=[BALL_RGBA],
                                                      fill_mode="MajorWireframe", line_radii=0.0005))
    m.scalar(child(ent, "length"), msg.length)
    m.scalar(child(ent, "tcp_length"), msg.tcp_length)
    m.scalar(child(ent, "planning_time_s"), msg.planning_time_s)
    m.scalar(child(ent, "waypoints"), len(msg.waypoints))


@mapper(JointTrajectory, text=True, views={LOG: ("",)})
def _trajectory(m: Mirror, ent, msg: JointTrajectory):
    # a command: a line in the task log, and where it takes the TCP
    dur = float(msg.times[-1]) if len(msg.times) else 0.0
    m.log(ent, rr.TextLog(f"{summary_line(msg)} points={len(msg.times)} duration={dur:.2f}s",
                          level=rr.TextLogLevel.INFO))
    tcp = tcp_positions(m, msg.joint_names, msg.positions) if msg.positions.size else None
    if tcp is None and msg.positions.size:
        _cannot_draw(m, ent, "trajectory")
    elif tcp is not None and len(tcp):
        m.log(child(ent, "tcp"), rr.LineStrips3D([tcp], radii=PATH_RADIUS_M * 0.75, colors=TRAJ_RGB))
