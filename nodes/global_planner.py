"""global_planner: optimises a demonstration (paper IV.C) or plans a start-goal query, on request.

Consumes ``request`` pbd.PlanRequest (never dropped): a demonstration (joint path, gripper events, grasp and target
poses, held sample) or a start/goal pair, an optional obstacle map (occupied voxel centres in base), a planner name.
Produces ``result`` pbd.PlanResult with the request's ``request_id``: the demonstration with its non-functional parts
(reach, transport) re-planned between their demonstrated end points and its functional parts (grasp approach and
retreat, alignment and insertion) kept bit for bit, every part time-parameterised (toppra, the UR5's limits) and
re-checked against the cell at fine resolution; or ``success`` false and the ``reason`` (nothing to execute).
The algorithm is `nodes.planning` (plain code); this module turns messages into its calls and back. Deterministic
for a request's seed as long as the collision-check budget, not the wall-clock cap, ends each search.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nodes.planning.optimize import OptimizeParams, optimize_demonstration
from nodes.planning.plan import PLANNERS, PlannerParams, plan_between
from nodes.planning.scene import PlanningScene
from nodes.planning.segment import Demonstration, SegmentParams
from nodes.planning.tcp_shortcut import TcpShortcutParams
from nodes.planning.timing import time_parameterize, to_joint_trajectory
from pbd.contract import Input, Logic, NodeSpec, Output, header, param
from schemas import Path, PlanRequest, PlanResult
from sim.collision import HeldObject


@dataclasses.dataclass(frozen=True)
class GlobalPlannerParams:
    planner: str = param("rrtstar", doc="default planner (a request may name another)", choices=PLANNERS)
    check_budget: int = param(1500, unit="1", doc="collision checks per non-functional part (deterministic budget)",
                              ge=1)
    time_budget_s: float = param(5.0, unit="s", doc="wall-clock cap per part (safety net)", gt=0)
    tcp_shortcut: bool = param(True, doc="straighten planned parts in the TCP's space (Table I's measure)")
    functional_speed: float = param(0.2, unit="1", doc="fraction of the joint limits for functional parts",
                                    gt=0, le=1)
    simplify_steps: int = param(0, unit="1", ge=0,
                                doc="0: OMPL's full path simplification (wall-clock capped); > 0: this many "
                                    "vertex-reduction and shortcut attempts (reproducible on any machine and load)")
    grasp_radius: float = param(SegmentParams.grasp_radius, unit="m", gt=0,
                                doc="functional grasp approach / retreat: the TCP within this of the grasp pose "
                                    "(grasp_height 0) or of its vertical axis (nodes.planning.segment.SegmentParams)")
    grasp_height: float = param(SegmentParams.grasp_height, unit="m", ge=0,
                                doc="0: a sphere; > 0: a cylinder up to this far above the grasp")
    target_radius: float = param(SegmentParams.target_radius, unit="m", gt=0,
                                 doc="functional alignment / insertion: the TCP within this of the release pose "
                                     "(target_height 0) or of its vertical axis")
    target_height: float = param(SegmentParams.target_height, unit="m", ge=0,
                                 doc="0: a sphere; > 0: a cylinder up to this far above the release pose")


def _held(msg: PlanRequest) -> HeldObject | None:
    return HeldObject(msg.held_object, msg.object_in_tcp.matrix()) if msg.held_object else None


class GlobalPlanner(Logic):
    """Plan requests in, plan results out (``self.cell``: the pipeline's cell)."""

    def __init__(self, params: GlobalPlannerParams):
        super().__init__(params)
        self.scene = PlanningScene(self.cell)

    def on_request(self, msg: PlanRequest):
        return [("result", self.plan(msg))]

    def plan(self, msg: PlanRequest) -> PlanResult:
        p = self.params
        out = PlanResult(header=header(msg, "base"), request_id=msg.request_id, target_pose=msg.target_pose,
                         hole_pose=msg.hole_pose, held_object=msg.held_object, object_in_tcp=msg.object_in_tcp,
                         opening_grasp=msg.opening_grasp)
        names = list(self.cell.arm_joint_names)
        if msg.joint_names and list(msg.joint_names) != names:
            out.reason = f"joint_names {msg.joint_names} are not the cell's {names}"
            return out
        planner = msg.planner or p.planner
        if planner not in PLANNERS:
            out.reason = f"unknown planner {planner!r}; choose one of {PLANNERS}"
            return out
        pp = PlannerParams(planner=planner, check_budget=p.check_budget, time_budget_s=p.time_budget_s,
                           simplify_steps=p.simplify_steps)
        self.scene.set_obstacles(np.asarray(msg.obstacles, dtype=float) if len(msg.obstacles) else None,
                                 msg.voxel_size)
        if len(msg.times) == 0:
            return self._query(msg, pp, out)
        try:
            demo = Demonstration(times=np.asarray(msg.times), q=np.asarray(msg.positions), t_close=msg.t_close,
                                 t_open=msg.t_open, T_base_grasp=msg.grasp_pose.matrix(),
                                 T_base_target=msg.target_pose.matrix(), held=_held(msg),
                                 opening_free=msg.opening_free, opening_grasp=msg.opening_grasp)
            seg = SegmentParams(grasp_radius=p.grasp_radius, grasp_height=p.grasp_height,
                                target_radius=p.target_radius, target_height=p.target_height)
            res = optimize_demonstration(self.scene, demo, pp, segmentation=seg, seed=msg.seed, params=OptimizeParams(
                functional_speed=p.functional_speed, tcp_shortcut=TcpShortcutParams() if p.tcp_shortcut else None))
        except ValueError as exc:
            out.reason = f"bad demonstration: {exc}"
            return out
        if not res.success:
            out.reason = res.reason
            return out
        out.success = True
        out.path = Path(header=out.header, joint_names=names, waypoints=res.q, tcp_length=res.tcp_length,
                        length=float(np.sum(np.linalg.norm(np.diff(res.q, axis=0), axis=1))), planner=planner,
                        planning_time_s=res.planning_time_s)
        out.segment_kinds = [s.kind for s in res.segments]
        out.segment_functional = [s.functional for s in res.segments]
        out.trajectories = [to_joint_trajectory(tp, names, stamp_ns=msg.header.stamp_ns) for tp in res.timed]
        out.demo_tcp_length = res.demo_tcp_length
        out.exec_time_s = res.exec_time_s
        return out

    def _query(self, msg: PlanRequest, pp: PlannerParams, out: PlanResult) -> PlanResult:
        self.scene.set_attachment(msg.opening_grasp if msg.held_object else msg.opening_free, _held(msg))
        r = plan_between(self.scene, np.asarray(msg.start, dtype=float), np.asarray(msg.goal, dtype=float), pp,
                         seed=msg.seed)
        if not r.success:
            out.reason = r.reason
            return out
        c = self.cell
        try:
            tp = time_parameterize(r.path, c.joint_velocity_limit, c.joint_acceleration_limit)
        except ValueError as exc:
            out.reason = str(exc)
            return out
        ok, why = self.scene.check_path(tp.positions)
        if not ok:
            out.reason = f"the time-parameterised path failed the re-check: {why}"
            return out
        names = list(c.arm_joint_names)
        out.success = True
        out.path = Path(header=out.header, joint_names=names, waypoints=r.path, length=r.joint_length,
                        tcp_length=r.tcp_length, planner=r.planner, planning_time_s=r.planning_time_s)
        out.segment_kinds, out.segment_functional = ["query"], [False]
        out.trajectories = [to_joint_trajectory(tp, names, stamp_ns=msg.header.stamp_ns)]
        out.exec_time_s = tp.duration
        return out


NODE = NodeSpec(
    name="global_planner", logic=GlobalPlanner, params=GlobalPlannerParams, needs_cell=True,
    inputs={"request": Input(PlanRequest, source="master/plan_request", policy="all",
                             doc="demonstration or start/goal, with a request id")},
    outputs={"result": Output(PlanResult, doc="the plan or why none, same request id")},
)

__all__ = ["NODE", "GlobalPlanner", "GlobalPlannerParams"]
