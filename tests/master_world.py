"""A scripted stand-in for the cell around the master, without a bus (tests of nodes/master).

A point robot: the six joints are the TCP position (m) and three unused ones, the tool pointing down; it follows
joint trajectories by linear interpolation, splices a trajectory whose start lies inside the running one, holds on
a stop. Its gripper grasps the sample at a close; the sample sits in the hand at an offset the tracker reports. The
sample drops into the (true) hole when its bottom is over it within the clearance; elsewhere the disk top pushes
it up in the hand (the adaptive gripper yields). A fake global planner (pbd.PlanRequest -> pbd.PlanResult, the
real segment kinds), a fake local replanner acting as the real one does (on the plan, the running trajectory and
each found hole estimate: a tail to the old goal moved with the hole, pbd.ReplanResult), camera heartbeat, hole
estimator (true hole + an error) and tracker answer in sim time. Failures are injected by name.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nodes.master.interfaces import DemoView, GripperEventView
from nodes.planning.local import goal_from_hole
from schemas import (GripperState, HoleEstimate, JointState, JointTrajectory, ObjectPose, Path, PlanRequest,
                     PlanResult, Pose, PoseStamped, ReplanResult, RobotStatus, TaskCommand)
from pbd.contract import header, to_ns

JOINTS = [f"j{i}" for i in range(6)]
R_TOOL = np.diag([1.0, -1.0, -1.0])  # tool z down
DT = 0.008
HOLE_TRUE = np.array([0.55, 0.20, 0.10])  # hole centre on the disk top (base), z up
HOLE_Z_DEPTH = 0.016
SAMPLE_R, HOLE_R, SAMPLE_H = 0.01475, 0.0151, 0.03
GRASP_XYZ = np.array([0.30, -0.20, 0.15])  # TCP at the grasp


def fk(q) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_TOOL
    T[:3, 3] = q[:3]
    return T


def point_ik(T_targets, q_seed):
    """IK of the point robot: the TCP position; refuses orientations other than the tool's."""
    out = []
    for T in T_targets:
        if not np.allclose(T[:3, :3], R_TOOL, atol=1e-6):
            raise ValueError("point robot: orientation not reachable")
        out.append(np.r_[T[:3, 3], 0.0, 0.0, 0.0])
    return np.array(out)


def _traj(times, positions, start_ns=0) -> JointTrajectory:
    return JointTrajectory(header=header(0, "base"), joint_names=list(JOINTS), start_ns=start_ns,
                           times=np.asarray(times, float), positions=np.asarray(positions, float))


def _line(p0, p1, n):
    return p0 + np.linspace(0.0, 1.0, n)[:, None] * (p1 - p0)


KINDS = ("reach", "grasp_approach", "grasp_retreat", "transport", "alignment_insertion", "release_retreat")


def taught_segments():
    """The fake planner's optimised demonstration: (kind, functional, times, positions) per segment, each from
    rest to rest: start -> above the grasp -> grasp -> lifted -> above the taught target -> inserted -> up."""
    start = np.r_[0.30, -0.20, 0.30, 0, 0, 0]
    grasp = np.r_[GRASP_XYZ, 0, 0, 0]
    up = np.r_[0, 0, 0.05, 0, 0, 0]
    above = np.r_[HOLE_TRUE + [0.0, 0.0, 0.06 + 0.01 + SAMPLE_H / 2], 0, 0, 0]  # demonstrated target, not moved
    inserted = above - np.r_[0, 0, 0.012, 0, 0, 0]
    pts = [(start, grasp + up, 8), (grasp + up, grasp, 5), (grasp, grasp + 2 * up, 6), (grasp + 2 * up, above, 20),
           (above, inserted, 5), (inserted, inserted + up, 5)]
    return [(k, k not in ("reach", "transport"), np.arange(n) * 0.1, _line(a, b, n))
            for k, (a, b, n) in zip(KINDS, pts)]


def taught_path():
    """The demonstration's path: the segments joined (times, positions (k, 6), t_close, t_open)."""
    segs = taught_segments()
    P = np.vstack([segs[0][3]] + [g[3][1:] for g in segs[1:]])
    t = np.arange(len(P)) * 0.1
    n_close = sum(len(g[3]) - 1 for g in segs[:2])
    n_open = sum(len(g[3]) - 1 for g in segs[:5])
    return t, P, t[n_close], t[n_open]


def demonstration(method="kinesthetic") -> DemoView:
    t, P, tc, to = taught_path()
    t = t * 2.0  # the user was slower
    T_target = np.eye(4)
    T_target[:3, 3] = HOLE_TRUE + [0, 0, SAMPLE_H / 2 - 0.012]
    T_hole = np.eye(4)
    T_hole[:3, 3] = HOLE_TRUE
    i_open = int(np.searchsorted(t, to * 2))
    return DemoView(method=method, joint_names=list(JOINTS), times=t, positions=P + 0.001, tcp_positions=P[:, :3],
                    gripper_events=[GripperEventView(tc * 2, "close", 0.034), GripperEventView(to * 2, "open", 0.04)],
                    T_base_grasp=fk(P[11]), T_base_release=fk(P[i_open]), T_base_target=T_target, teach_time_s=8.0,
                    object_path_length=0.5, subject="s1", object="sample_0", target="hole_0", T_base_hole=T_hole)


class World:
    """Runs a :class:`nodes.master.machine.TaskMachine` against the fakes; ``fail`` names injected failures:

    ``tracker_dies_at`` / ``camera_dies_at`` / ``hole_dies_at`` (s): that node stops publishing;
    ``robot_contact_at`` (s): the robot stops on an unexpected contact; ``plan_fails``: optimise | move;
    ``hole_jump_at`` (s) / ``hole_jump`` (m): the hole moves then (the disk settling); ``replan_fails``: bool;
    ``reject_trajectory_after`` (s): the robot refuses trajectories from then on; ``hole_not_found``: the
    estimator never finds the hole; ``grasp_fails``: bool;
    ``planner_silent`` / ``replanner_silent``: the global / local planner never answers. ``hole_error``: estimate minus truth (m, base)."""

    def __init__(self, machine, hole_error=(0.0003, -0.0002, 0.0), grasp_offset=(0.0012, -0.0008, 0.052),
                 disk_shift=(0.004, 0.003, 0.0), **fail):
        self.m = machine
        self.fail = fail
        self.t_ns = 0
        self.q = np.r_[0.30, -0.20, 0.30, 0, 0, 0]
        self.qd = np.zeros(6)
        self.traj: JointTrajectory | None = None
        self.next: JointTrajectory | None = None
        self.mode, self.stopped, self.reason = "hold", False, ""
        self.accepted = self.rejected = 0
        self.last_cmd = ("", True, "")
        self.status_dirty = True
        self.opening, self.grasped, self.grip_at = 0.08, False, None
        self.t_tcp_nominal = np.array(grasp_offset, float)  # object centre in the tool frame, unloaded
        self.t_tcp_obj = self.t_tcp_nominal.copy()  # ... as the disk top pushes it (elastic in the hand)
        self.hole = HOLE_TRUE + np.asarray(disk_shift)  # the disk turned since the demonstration
        self.hole_error = np.asarray(hole_error, float)
        self.enabled: dict[str, bool] = {}
        self.enable_log: list = []
        self.inbox: list = []  # (due_ns, handler, msg)
        self.states: list = []
        self.outputs: list = []
        self.skills: list = []
        self.stops: list = []
        self.sent: dict[str, int] = {}
        self.in_hole = False
        self.released_T = None  # the released sample's pose in base (the tracker keeps following it)
        self.plan: PlanResult | None = None  # the fake local replanner's state
        self.running: JointTrajectory | None = None
        self.last_goal = None
        self.plan_requests: list = []
        self.replans: list = []  # (hole stamp, T_goal) of the fake replanner

    # ------------------------------------------------------------ the master's outputs
    def route(self, out):
        for name, msg in out:
            self.outputs.append((self.t_ns, name, msg))
            self.sent[name] = self.sent.get(name, 0) + 1
            if name == "task_state":
                self.states.append(msg)
            elif name == "trajectory":
                self.running = msg
                self._trajectory(msg)
            elif name == "stop":
                self.stops.append(msg.reason)
                self._halt(msg.reason, "stop")
            elif name == "gripper":
                self.last_cmd = ("gripper", True, msg.action)
                self.accepted += 1
                self.status_dirty = True
                self.grip_at = (self.t_ns + to_ns(0.2), msg.action)
            elif name == "enable":
                self.enabled[msg.node] = msg.enabled
                self.enable_log.append((self.t_ns, msg.node, msg.enabled))
            elif name == "plan_request":
                self.plan_requests.append(msg)
                self._plan(msg)
            elif name == "plan":
                self.plan, self.last_goal = msg, None
            elif name == "skill":
                self.skills.append(msg)

    def _trajectory(self, tr: JointTrajectory):
        if self.fail.get("reject_trajectory_after") is not None and \
                self.t_ns >= to_ns(self.fail["reject_trajectory_after"]):
            self.last_cmd = ("trajectory", False, "trajectory: joint j2 velocity 3.4 rad/s over its limit 3.1 rad/s")
            self.rejected += 1
            self.status_dirty = True
            return
        if tr.start_ns == 0:  # as the sim: 0 = start on arrival
            tr = dataclasses.replace(tr, start_ns=self.t_ns)
        self.last_cmd = ("trajectory", True, "trajectory")
        self.accepted += 1
        self.status_dirty = True
        if self.traj is not None and self.mode == "trajectory" and tr.start_ns > self.t_ns:
            self.next = tr
        else:
            self.traj, self.next = tr, None
        self.mode, self.stopped = "trajectory", False

    def _halt(self, reason, cmd=""):
        self.traj = self.next = None
        self.mode, self.stopped, self.reason = "stopped", True, reason
        self.qd = np.zeros(6)
        if cmd:
            self.last_cmd = (cmd, True, "stop")
            self.accepted += 1
        self.status_dirty = True

    def _plan(self, req: PlanRequest):
        if self.fail.get("planner_silent"):
            return
        kind = "optimise" if len(req.times) else "move"
        res = PlanResult(header=req.header, request_id=req.request_id, target_pose=req.target_pose,
                         hole_pose=req.hole_pose, held_object=req.held_object, object_in_tcp=req.object_in_tcp,
                         opening_grasp=req.opening_grasp)
        if self.fail.get("plan_fails") == kind:
            res.reason = f"{kind}: no collision-free path (fake)"
        elif kind == "optimise":
            segs = taught_segments()
            res.success = True
            res.segment_kinds = [g[0] for g in segs]
            res.segment_functional = [g[1] for g in segs]
            res.trajectories = [_traj(g[2], g[3]) for g in segs]
            res.path = Path(joint_names=list(JOINTS), waypoints=taught_path()[1], tcp_length=0.81, planner="fake",
                            planning_time_s=1.5)
            res.demo_tcp_length = 1.02
        else:  # move
            P = _line(np.asarray(req.start), np.asarray(req.goal), 20)
            res.success, res.segment_kinds, res.segment_functional = True, ["query"], [False]
            res.trajectories = [_traj(np.arange(20) * 0.1, P)]
        self.inbox.append((self.t_ns + to_ns(0.3), self.m.on_plan_result, res))

    def _local_replanner(self, est: HoleEstimate):
        """As nodes/local_replanner.py: while the running trajectory ends at the plan's transport goal (or a tail
        near it), a found estimate whose goal moved past 2 mm gives a tail from 0.1 s after the observation."""
        if self.plan is None or self.running is None or not est.found or self.fail.get("replanner_silent"):
            return
        tr = self.plan.trajectories[self.plan.segment_kinds.index("transport")]
        T_goal_old = fk(tr.positions[-1])
        if np.linalg.norm(self.running.positions[-1][:3] - T_goal_old[:3, 3]) > 0.1:
            return
        T_goal = goal_from_hole(self.plan.hole_pose.matrix(), est.pose.matrix(), T_goal_old)
        if self.last_goal is not None and np.linalg.norm(T_goal[:3, 3] - self.last_goal[:3, 3]) <= 0.002:
            return
        rid, due = str(est.header.stamp_ns), self.t_ns + to_ns(0.02)
        if self.fail.get("replan_fails"):
            res = ReplanResult(header=est.header, request_id=rid, reason="local RRT*: start and goal not connected "
                                                                         "in the ball")
            self.inbox.append((due, self.m.on_replan_result, res))
            return
        self.last_goal = T_goal
        self.replans.append((est.header.stamp_ns, T_goal))
        t_loc = est.header.stamp_ns + to_ns(0.1)
        q_loc = self._evaluate(self.running, t_loc)
        q_goal = np.r_[T_goal[:3, 3], 0, 0, 0]
        n = 10
        tail = _traj(np.arange(n) * 0.1, _line(q_loc, q_goal, n), start_ns=t_loc)
        tail.header = header(est.header.stamp_ns, "base")
        res = ReplanResult(header=est.header, request_id=rid, success=True, start_ns=t_loc, q_start=q_loc,
                           q_goal=q_goal, plan_time_s=0.012)
        self.inbox.append((due, self.m.on_replan_trajectory, tail))
        self.inbox.append((due, self.m.on_replan_result, res))

    # ------------------------------------------------------------ the world
    @staticmethod
    def _evaluate(tr: JointTrajectory, t_ns: int) -> np.ndarray:
        t = (t_ns - tr.start_ns) * 1e-9
        return np.array([np.interp(t, tr.times, tr.positions[:, j]) for j in range(6)])

    def _physics(self):
        if self.next is not None and self.t_ns >= self.next.start_ns:
            self.traj, self.next = self.next, None
        q_prev = self.q.copy()
        if self.mode == "trajectory" and self.traj is not None and self.t_ns >= self.traj.start_ns:
            self.q = self._evaluate(self.traj, self.t_ns)
            if self.t_ns >= self.traj.start_ns + to_ns(self.traj.times[-1]):
                self.mode, self.traj = "hold", None
                self.status_dirty = True
        self.qd = (self.q - q_prev) / DT
        if self.grip_at is not None and self.t_ns >= self.grip_at[0]:
            act = self.grip_at[1]
            self.grip_at = None
            if act == "close":
                self.grasped = not self.fail.get("grasp_fails")
                self.opening = 0.034 if self.grasped else 0.0
                self.released_T = None
            else:
                if self.grasped:
                    self._drop()
                self.grasped, self.opening = False, 0.08
        if self.grasped:  # the disk top pushes the held sample up unless it is over the hole
            self.t_tcp_obj = self.t_tcp_nominal.copy()
            c = self.q[:3] + R_TOOL @ self.t_tcp_obj
            bottom = c - [0, 0, SAMPLE_H / 2]
            lateral = np.hypot(*(bottom[:2] - self.hole[:2]))
            floor = self.hole[2] - HOLE_Z_DEPTH if lateral < HOLE_R - SAMPLE_R else self.hole[2]
            if lateral < HOLE_R + SAMPLE_R and bottom[2] < floor:
                self.t_tcp_obj[2] -= floor - bottom[2]  # slides in the hand (tool z is down)
            self.held_in_hole = bool(lateral < HOLE_R - SAMPLE_R and bottom[2] < self.hole[2] - 0.0003)
        at = self.fail.get("hole_jump_at")
        if at is not None and self.t_ns >= to_ns(at) and not getattr(self, "_jumped", False):
            self._jumped = True
            self.hole = self.hole + np.asarray(self.fail["hole_jump"], float)
        at = self.fail.get("robot_contact_at")
        if at is not None and self.t_ns >= to_ns(at) and not self.stopped:
            self._halt("unexpected contact sample_0 / carrier_disk: 41.2 N > 30.0 N")

    def _drop(self):
        """Released: the sample falls into the hole when its bottom is within the clearance (+0.5 mm: it
        self-centres, as in the sim) of the true hole axis, else it stays on the disk top (or where it is)."""
        c = self.q[:3] + R_TOOL @ self.t_tcp_obj
        bottom = c - [0, 0, SAMPLE_H / 2]
        lateral = np.hypot(*(bottom[:2] - self.hole[:2]))
        if lateral < HOLE_R - SAMPLE_R + 0.0005 and bottom[2] < self.hole[2] + 0.002:
            bottom = np.r_[self.hole[:2], self.hole[2] - HOLE_Z_DEPTH]
        self.released_T = np.eye(4)
        self.released_T[:3, 3] = bottom + [0, 0, SAMPLE_H / 2]
        self.in_hole = bool(bottom[2] < self.hole[2] - 0.003)

    def _alive(self, node, t_s):
        at = self.fail.get(f"{node}_dies_at")
        return at is None or t_s < at

    def step(self):
        self.t_ns += to_ns(DT)
        t_s = self.t_ns * 1e-9
        k = int(round(t_s / DT))
        self._physics()
        m, h = self.m, header(self.t_ns, "base")
        self.route(m.on_joint_states(JointState(header=h, name=list(JOINTS), position=self.q.copy(),
                                                velocity=self.qd.copy(), effort=np.zeros(6))))
        T = fk(self.q)
        self.route(m.on_ee_pose(PoseStamped(header=h, child_frame_id="tcp", pose=Pose.from_matrix(T))))
        if k % 4 == 0:
            self.route(m.on_gripper_state(GripperState(header=h, opening=self.opening, grasped=self.grasped,
                                                       object="sample_0" if self.grasped else "")))
        if self.status_dirty or k % 12 == 0:
            self.status_dirty = False
            inp, ok, detail = self.last_cmd
            self.route(m.on_status(RobotStatus(header=h, mode=self.mode, stopped=self.stopped, reason=self.reason,
                                               last_command=inp, accepted=ok, detail=detail,
                                               commands_accepted=self.accepted, commands_rejected=self.rejected)))
        cam_on = self.enabled.get("depth_camera") and self._alive("camera", t_s)
        if cam_on and k % 12 == 0:
            self.route(m.on_camera(self.t_ns))
        if cam_on and self.enabled.get("hole_estimator") and self._alive("hole", t_s) and k % 25 == 0:
            est = HOLE_TRUE + self.hole_error + (self.hole - HOLE_TRUE)
            found = not self.fail.get("hole_not_found") and self.grasped
            hm = HoleEstimate(header=h, found=found, pose=Pose(position=est), inliers=500, message="fake estimate",
                              views=1)
            self.route(m.on_hole(hm))
            self._local_replanner(hm)
        tracking = cam_on and self.enabled.get("tracker") and self._alive("tracker", t_s)
        if tracking and k % 8 == 0 and (self.grasped or self.released_T is not None):
            if self.grasped:  # in the gripper frame
                T, frame = np.eye(4), "tcp"
                T[:3, :3] = R_TOOL.T  # object z up in base
                T[:3, 3] = self.t_tcp_obj
            else:  # released: where it lies, in base
                T, frame = self.released_T, "base"
            self.route(m.on_object_pose(ObjectPose(header=header(self.t_ns, frame), object="sample_0",
                                                   pose=Pose.from_matrix(T), fitness=0.9, rmse=0.0004,
                                                   tracking=True)))
        due = [x for x in self.inbox if x[0] <= self.t_ns]
        self.inbox = [x for x in self.inbox if x[0] > self.t_ns]
        for _, fn, msg in due:
            self.route(fn(msg))

    def command(self, command, **kw):
        self.route(self.m.on_command(TaskCommand(header=header(self.t_ns), command=command, **kw)))

    def run_until(self, pred, max_s=60.0):
        end = self.t_ns + to_ns(max_s)
        while not pred() and self.t_ns < end:
            self.step()
        return pred()

    def deliver_demo(self, method="kinesthetic"):
        d = demonstration(method)
        d.stamp_ns = self.t_ns
        self.route(self.m.on_demonstration(d))

    def visited(self):
        out = []
        for s in self.states:
            if not out or out[-1] != s.state:
                out.append(s.state)
        return out
