"""local_replanner: replans the tail of the running transport towards the hole the camera sees (paper IV.D, Fig. 5).

Consumes ``plan`` pbd.PlanResult (the global plan: its transport's end is the old goal; the demonstrated hole, the
held sample), ``trajectory`` pbd.JointTrajectory (what the robot is executing, as sent to the sim: ``start_ns``, or
the header stamp when 0, is when it started) and ``hole`` pbd.HoleEstimate (the hole in base; its stamp is when it
was observed: x_observ; one that found no hole is ignored). Produces ``trajectory`` pbd.JointTrajectory: the new
tail, to start at sim time ``start_ns`` (x_start_loc, at least ``lookahead_s`` after the observation) with the
running trajectory's position and velocity there (the sim's preemption replaces the running tail from then on); and
``result`` pbd.ReplanResult for every estimate acted on (``request_id``: the estimate's stamp), saying why when it failed (then the robot keeps
the running path and nothing is sent). A new estimate is acted on when the goal moved by more than
``replan_threshold``. The algorithm is `nodes.planning.local` (plain code).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nodes.planning.local import LocalParams, LocalReplanner, goal_from_hole
from nodes.planning.scene import PlanningScene
from pbd.contract import Input, Logic, NodeSpec, Output, header, param
from schemas import HoleEstimate, JointTrajectory, PlanResult, ReplanResult
from sim.collision import HeldObject
from sim.motion import from_message


@dataclasses.dataclass(frozen=True)
class LocalReplannerParams:
    lookahead_s: float = param(0.1, unit="s", doc="x_start_loc this far after x_observ on the running trajectory",
                               gt=0)
    replan_threshold: float = param(0.002, unit="m", doc="replan when the goal moves more than this", ge=0)
    connect_checks: int = param(200, unit="1", doc="collision checks of the connectivity test in the ball", ge=1)
    rrtstar_checks: int = param(150, unit="1", doc="collision checks of the RRT* in the ball", ge=1)
    fallback: bool = param(True, doc="use the global planner when the (widened) ball does not connect")
    shifted_tail: bool = param(True, doc="try the running tail shifted onto the new goal (its own timing) before "
                                         "the straight segment and Fig. 5's ball search")
    shift_share: float = param(0.5, unit="1", gt=0, le=1,
                               doc="share of the joint limits the shifted tail's bend may add (a shorter bend, a "
                                   "later x_start_loc, when it is larger)")
    seed: int = param(0, unit="1", doc="seed of the searches (with the estimate's stamp)", ge=0)


class LocalReplannerLogic(Logic):
    """Holds the plan and the running trajectory; acts on hole estimates."""

    def __init__(self, params: LocalReplannerParams):
        super().__init__(params)
        lp = LocalParams()
        self.local_params = dataclasses.replace(
            lp, lookahead_s=params.lookahead_s, replan_threshold=params.replan_threshold,
            connect_checks=params.connect_checks, fallback_enabled=params.fallback,
            direct=lp.direct if params.shifted_tail else tuple(k for k in lp.direct if k != "shifted"),
            shift_share=params.shift_share,
            rrtstar=dataclasses.replace(lp.rrtstar, check_budget=params.rrtstar_checks))
        self.scene = PlanningScene(self.cell)
        self.replanner = LocalReplanner(self.scene, self.local_params)
        self.plan: PlanResult | None = None
        self.T_goal_old: np.ndarray | None = None
        self.q_goal_old: np.ndarray | None = None
        self.running = None

    def on_plan(self, msg: PlanResult):
        if not msg.success or "transport" not in msg.segment_kinds:
            return None
        self.plan = msg
        tr = msg.trajectories[msg.segment_kinds.index("transport")]
        self.q_goal_old = np.asarray(tr.positions[-1], dtype=float)
        self.T_goal_old = self.scene.kin.T_base_tcp(self.q_goal_old)
        held = HeldObject(msg.held_object, msg.object_in_tcp.matrix()) if msg.held_object else None
        self.scene.set_attachment(msg.opening_grasp if held else None, held)
        self.replanner.last_goal_tcp = None
        return None

    def on_trajectory(self, msg: JointTrajectory):
        t0 = (msg.start_ns or msg.header.stamp_ns) * 1e-9
        self.running = from_message(msg, t0)
        return None

    def on_hole(self, msg: HoleEstimate):
        if self.plan is None or self.running is None or not msg.found:
            return None  # an estimate that found no hole carries the taught target back: nothing to act on
        # only while the robot runs towards the transport's goal (or a tail we sent)
        end = self.scene.kin.T_base_tcp(self.running.p[-1])[:3, 3]
        if np.linalg.norm(end - self.T_goal_old[:3, 3]) > 0.1:
            return None
        T_goal = goal_from_hole(self.plan.hole_pose.matrix(), msg.pose.matrix(), self.T_goal_old)
        if not self.replanner.needs_replan(T_goal):
            return None
        t_obs = msg.header.stamp_ns * 1e-9
        res = self.replanner.replan(self.running, t_obs, T_goal, self.q_goal_old,
                                    seed=self.params.seed * 1000003 + msg.header.stamp_ns % 1000003)
        out = ReplanResult(header=header(msg, "base"), request_id=str(msg.header.stamp_ns), success=res.success,
                           reason=res.reason, start_ns=int(round(res.t_start * 1e9)), q_start=res.q_start_loc,
                           q_goal=res.q_goal, ball_center=np.zeros(0) if res.ball[0] is None else res.ball[0],
                           ball_radius=float(res.ball[1]), fallback=bool(res.fallback or "timing_fallback" in res.info),
                           plan_time_s=res.plan_s)
        if not res.success:
            return [("result", out)]
        tail = JointTrajectory(header=header(msg, "base"), joint_names=list(self.cell.arm_joint_names),
                               start_ns=out.start_ns, times=res.tail.times.copy(), positions=res.tail.positions.copy(),
                               velocities=res.tail.velocities.copy())
        return [("trajectory", tail), ("result", out)]


NODE = NodeSpec(
    name="local_replanner", logic=LocalReplannerLogic, params=LocalReplannerParams, needs_cell=True,
    inputs={"plan": Input(PlanResult, source="global_planner/result", policy="latest",
                          doc="the global plan (its transport's goal, the demonstrated hole)"),
            "trajectory": Input(JointTrajectory, source="master/trajectory", policy="all",
                                doc="what the robot executes"),
            "hole": Input(HoleEstimate, source="hole_estimator/hole", policy="latest", doc="the hole estimate")},
    outputs={"trajectory": Output(JointTrajectory, doc="the new tail, start_ns = x_start_loc"),
             "result": Output(ReplanResult, doc="what was done for an estimate, or why not")},
)
