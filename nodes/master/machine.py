"""The master's state machine (paper IV, "PbD Master"): teaching, optimisation, execution with local replanning,
the "Z" alignment and verification, and the supervision that keeps the robot safe. Pure logic: no bus, no wall
clock; time is the sim time of the messages it is given (ns).

States (``TaskState.state``) and what moves them::

    idle --teach(method)--> teach --demonstration--> optimise (pbd.PlanRequest: the global planner segments
          the demonstration and re-plans its non-functional parts) --pbd.PlanResult--> ready (skill)
    ready --execute / run(cycles)--> execute          (disk turned to a new angle; the plan and the taught hole
                                                        sent to the local replanner and the hole estimator; the
                                                        optimised path up to the transport's end sent, then the
                                                        observation legs (`nodes.master.viewpoint`: to a pose whose
                                                        camera sees the taught hole, a dwell, back), the grasp
                                                        timed; from the transport's end: camera, hole estimator,
                                                        tracker on)
    execute --fresh hole estimate found--> observe_hole --the local replanner's pbd.ReplanResult and tail-->
    replan (the tail relayed to the robot) --> execute (spliced; the replanner may splice again, max_replans)
    execute --tail done, fresh in-hand pose--> align (a straight approach to above the estimated hole corrected
          by the tracker's in-hand pose, then the Z in the estimated hole plane)
    align --Z done, the sample dropped into the hole, or (release_after_descent) the descent at the estimated
          centre done--> release --gripper open (then, with verify_lift, the open gripper up)--> verify --the
          released sample within the hole's edges (tracker, or with verify_lift the camera's points)--> done
                                                                  (release_first, the default; see MasterParams)
    align --the held sample within the hole's edges--> verify --confirmed--> release --open--> done  (paper order)
    done --cycles left--> execute (next cycle: the disk turned to a new angle, path back to the start)
    any --abort / a failure--> failed                 (robot stopped in place, with the reason)
    ready | done | failed --optimise--> optimise;  --teach--> teach;  done | failed --reset--> ready or idle

Failures that stop the robot (``Stop`` with the reason, then ``failed``): a required input goes stale (its node
died or its sensor stopped: ``stale(source)`` from the runtime, or no message within its timeout in sim time), a
plan or replan fails or times out (the local replanner's first answer), the robot refuses a command or stops by itself (unexpected contact), the
grasp does not hold, no hole estimate in time (the master does not guess the hole), the sample not in the hole.

Sources the master supervises: ``robot`` (joint_states, status), ``camera`` (a camera heartbeat such as
camera_info), ``hole`` (hole estimates), ``tracker`` (in-hand object poses); which are required depends on the
state (``_required``). Outputs are ``(output, message)`` pairs: ``task_state``, ``stop``, ``trajectory``,
``gripper``, ``enable``, ``cycle``, ``plan_request`` (pbd.PlanRequest), ``plan`` (pbd.PlanResult, the skill's
plan for the local replanner), ``hole_target`` (PoseStamped, the taught hole for the hole estimator) and ``skill``
(a :class:`nodes.master.skill.Skill` to save).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Callable

import numpy as np

from pbd.contract import header, param, to_ns
from schemas import (Enable, GripperCommand, GripperState, HoleEstimate, JointState, JointTrajectory, ObjectPose,
                     PlanResult, Pose, PoseStamped, ReplanResult, RobotStatus, Scalar, Stop, TaskCommand, TaskState)
from sim.kinematics import inv_T

from .interfaces import DemoView, GripperEventView, chain, plan_request, query_request, skill_plan
from .skill import Skill
from .zmotion import ZMotionSpec, check_insertion, released_in_hole, straight_line, z_motion

Observer = Callable[..., tuple]
"""``observer(q_ref, T_base_hole, held, T_tcp_object, opening) -> (viewpoint, times, positions, velocities)``: the
move from the transport's end to an observation pose that sees the hole (`nodes.master.viewpoint.Observer`);
raises ValueError saying why there is none. Its optional ``free(positions, opening) -> bool`` (every state of a
joint path collision free in the described cell, gripper open, nothing held) checks the master's own straight
moves that no planner made (the depart lift); without it they go unchecked."""

STATES = ("idle", "teach", "optimise", "ready", "execute", "observe_hole", "replan", "align", "verify",
          "release", "done", "failed")
PHASE = {"idle": "idle", "teach": "teaching", "optimise": "optimising", "ready": "idle",
         "execute": "executing", "observe_hole": "executing", "replan": "executing", "align": "verifying",
         "verify": "verifying", "release": "verifying", "done": "finished", "failed": "finished"}
METHODS = ("kinesthetic", "teleoperation", "pendant")
SOURCES = ("robot", "camera", "hole", "tracker")
_MOVING = ("execute", "observe_hole", "replan", "align", "verify", "release")


@dataclasses.dataclass(frozen=True)
class MasterParams:
    # supervision (sim time)
    robot_timeout_s: float = param(0.5, unit="s", doc="joint_states older than this (sim time) while the robot is "
                                                      "needed: robot stale", gt=0)
    camera_timeout_s: float = param(1.0, unit="s", doc="camera heartbeat timeout while the camera is on", gt=0)
    hole_timeout_s: float = param(1.5, unit="s", doc="hole estimate timeout while the hole estimator is on", gt=0)
    tracker_timeout_s: float = param(1.0, unit="s", doc="in-hand pose timeout while the tracker is on", gt=0)
    startup_grace_s: float = param(1.0, unit="s", doc="time a node switched on gets before its first message is "
                                                      "due", ge=0)
    plan_timeout_s: float = param(60.0, unit="s", doc="sim time an optimise / move request may take", gt=0)
    replan_timeout_s: float = param(0.5, unit="s", doc="sim time from a found hole estimate to the local "
                                                      "replanner's answer; then it is asked afresh (the plan sent "
                                                      "again) until hole_wait_s after the transport", gt=0)
    teach_timeout_s: float = param(900.0, unit="s", doc="sim time a demonstration may take", gt=0)
    # execution
    start_lead_s: float = param(0.05, unit="s", doc="a trajectory starts this long after it is sent (sim time)",
                                ge=0)
    settle_speed: float = param(0.02, unit="rad/s", doc="joint speed below which a finished trajectory is at rest",
                                gt=0)
    grasp_timeout_s: float = param(2.0, unit="s", doc="after the close event the gripper must report a grasp "
                                                      "within this", gt=0)
    hole_max_age_s: float = param(0.5, unit="s", doc="a hole estimate older than this is not used", gt=0)
    hole_wait_s: float = param(2.0, unit="s", doc="no found hole estimate by this long after the transport "
                                                  "ended (the robot resting above the taught hole, the camera "
                                                  "looking): stop, never guess the hole", ge=0)
    observe: bool = param(True, doc="after the transport, move to an observation pose that sees the taught hole "
                                    "(the sample over the hole hides it from the wrist camera), dwell there, then "
                                    "back; the local replanner splices the tail from there (False: observe from the "
                                    "transport's end)")
    observe_distance: float = param(0.22, unit="m", doc="camera to the taught hole along the line of sight at the "
                                                        "observation pose (tried first; then 0.26, 0.18, 0.30). "
                                                        "More than the D435's Min-Z (0.105 m at 424x240)", gt=0.11)
    observe_row: float = param(0.3, unit="1", doc="image row of the taught hole at the observation pose, as a "
                                                  "fraction of the height from the top (the fingers and the "
                                                  "sample fill the lower part)", gt=0, lt=1)
    camera_mode: str = param("424x240", doc="the depth camera's mode (its rows and intrinsics place the hole in the "
                                            "image at the observation pose)", choices=("424x240", "848x480"))
    observe_dwell_s: float = param(1.5, unit="s", doc="rest at the observation pose while the hole estimator "
                                                      "fuses its views", gt=0)
    observe_speed: float = param(1.0, unit="rad/s", doc="peak joint speed of the moves to and from the "
                                                        "observation pose", gt=0)
    max_replans: int = param(3, unit="1", doc="spliced tails relayed per cycle at most (the local replanner "
                                              "splices again when the estimate moves past its threshold)", ge=1)
    grasp_dwell_s: float = param(1.0, unit="s", doc="rest at the grasp while the gripper closes (inserted after "
                                                    "the grasp approach of the optimised path)", gt=0)
    approach_speed: float = param(0.02, unit="m/s", doc="TCP speed of the straight approach from the tail's end "
                                                        "to the Z's start above the hole", gt=0)
    turn_disk: bool = param(True, doc="ask the sim for a new disk angle at the start of every cycle (pbd.Scalar "
                                      "on cycle, unit 'random')")
    planner: str = param("", doc="planner named in the optimise request ('' = the global planner's default)")
    free_opening: float = param(0.05, unit="m", doc="gripper opening on the way to the grasp when the "
                                                    "demonstration states none (the planner checks the path with "
                                                    "it)", gt=0)
    plan_seed: int = param(0, unit="1", doc="seed named in the plan requests", ge=0)
    start_tolerance: float = param(0.01, unit="rad", doc="farther than this from the skill's start (any joint): "
                                                         "a free path there first", gt=0)
    tracker_max_age_s: float = param(0.3, unit="s", doc="an in-hand pose older than this is not used", gt=0)
    tracker_min_fitness: float = param(0.5, unit="1", doc="ICP fitness below which a pose is not used", ge=0, le=1)
    # Z motion (hole frame)
    z_amplitude: float = param(0.003, unit="m", doc="half-width of the Z search", gt=0)
    z_approach_height: float = param(0.01, unit="m", doc="sample bottom above the hole plane where the Z starts "
                                                         "(the replanner's goal)", gt=0)
    z_press_depth: float = param(0.0006, unit="m", doc="commanded depth below the hole plane during the search "
                                                       "(light downward compliance; in the sim, 1.2 mm and more "
                                                       "trip the 30 N contact stop)", ge=0)
    z_descent_s: float = param(2.0, unit="s", doc="descent at the hole centre", gt=0)
    z_pattern_s: float = param(6.0, unit="s", doc="duration of the Z strokes", gt=0)
    z_rate_hz: float = param(25.0, unit="Hz", doc="knots per second of the Z trajectory", gt=0)
    z_max_speed: float = param(0.05, unit="m/s", doc="peak TCP speed allowed in the Z", gt=0)
    # verification
    hole_radius: float = param(0.0151, unit="m", doc="hole radius (object model of the disk)", gt=0)
    sample_radius: float = param(0.01475, unit="m", doc="sample radius (object model)", gt=0)
    sample_height: float = param(0.03, unit="m", doc="sample height (object model; object frame at its centre) when "
                                                     "the cell does not describe the held sample's",
                                 gt=0)
    lateral_margin: float = param(0.0005, unit="m", doc="tracker accuracy added to the hole clearance", ge=0)
    min_insert_depth: float = param(0.0004, unit="m", doc="a held sample whose bottom is this far below the hole "
                                                        "plane has dropped into the hole (less than z_press_depth: "
                                                        "the gripper takes it no deeper)", ge=0)
    release_first: bool = param(True, doc="release at the end of the Z (or when the sample drops in) and verify "
                                          "the released sample; False: the paper's order (verify the held sample, "
                                          "then release). The sim's grip is firm: a held sample does not drop in")
    release_after_descent: bool = param(False, doc="with release_first: release at the end of the Z's descent at "
                                                  "the estimated hole centre (the held sample rests in the hole's "
                                                  "mouth when the estimate is good), before the lateral strokes; "
                                                  "the released sample is verified as always")
    depart_lift: float = param(0.05, unit="m", doc="a planned move back to the skill's start first takes the TCP "
                                                  "straight up this far (an open gripper may stand around a "
                                                  "released sample, which the planners' cell model does not hold: "
                                                  "a path planned from there may sweep the fingers through it), "
                                                  "unless a verified cycle's verify_lift rose as far already; the "
                                                  "highest of it, 1/2, 1/4 that is collision free in the described "
                                                  "cell; 0: off", ge=0)
    verify_lift: float = param(0.0, unit="m", doc="after the release the open gripper rises this far and the "
                                                "released sample is verified from the camera's points (its top "
                                                "face lower than on the disk, within the hole's edges); 0: from "
                                                "the tracker's object poses", ge=0)
    released_min_depth: float = param(0.003, unit="m", doc="a released sample's bottom at least this far below the "
                                                           "hole plane is in the hole", ge=0)
    release_settle_s: float = param(0.3, unit="s", doc="after the gripper opened, in-hand poses older than this "
                                                       "are not used to verify (the sample is still falling)", ge=0)
    verify_samples: int = param(2, unit="1", doc="consecutive fresh object poses inside the hole to confirm", ge=1)
    verify_timeout_s: float = param(2.0, unit="s", doc="time to confirm the insertion once verifying", gt=0)
    release_opening: float = param(0.036, unit="m", doc="gripper opening at which the release is done", gt=0)
    release_timeout_s: float = param(3.0, unit="s", doc="time the release may take", gt=0)
    # nodes switched by the master
    camera_node: str = param("depth_camera", doc="instance name of the depth camera (Enable.node)")
    hole_node: str = param("hole_estimator", doc="instance name of the hole estimator")
    tracker_node: str = param("tracker", doc="instance name of the in-hand tracker")
    demo_node: str = param("demonstration", doc="instance name of the node that records demonstrations")
    # skill file (the node shell)
    skill_file: str = param("", doc="skill file: loaded at start when it exists, written when teaching produces a "
                                    "skill ('' = neither)")
    skill_name: str = param("peg_in_hole", doc="name given to a taught skill")

    def __post_init__(self):
        if self.min_insert_depth >= self.z_press_depth:
            raise ValueError(f"min_insert_depth {self.min_insert_depth} m must be less than z_press_depth "
                             f"{self.z_press_depth} m (the Z takes the sample no deeper)")
        if self.hole_radius <= self.sample_radius:
            raise ValueError(f"hole_radius {self.hole_radius} m must exceed sample_radius {self.sample_radius} m")

    @property
    def zspec(self) -> ZMotionSpec:
        return ZMotionSpec(amplitude=self.z_amplitude, approach_height=self.z_approach_height,
                           press_depth=self.z_press_depth, descent_s=self.z_descent_s, pattern_s=self.z_pattern_s,
                           rate_hz=self.z_rate_hz, max_speed=self.z_max_speed)


IK = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``ik(T_base_tcp (k, 4, 4), q_seed (n,)) -> (k, n)`` joint positions, each seeded by the previous; raises
ValueError naming the pose it could not reach."""


def kinematics_ik(kin, pos_tol: float = 1e-4, rot_tol: float = 1e-3) -> IK:
    """An :data:`IK` over ``sim.kinematics.Kinematics`` (damped least squares, seeded pose by pose)."""
    def ik(T_targets: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
        out, q = [], np.asarray(q_seed, float)
        for i, T in enumerate(T_targets):
            r = kin.ik(T, q, pos_tol=pos_tol, rot_tol=rot_tol)
            if not r.success:
                raise ValueError(f"IK failed at pose {i} of {len(T_targets)}: position error "
                                 f"{r.position_error * 1e3:.2f} mm, rotation error {r.rotation_error:.4f} rad")
            q = r.q
            out.append(q)
        return np.array(out)
    return ik


@dataclasses.dataclass
class _Run:
    """What one execution (one cycle) keeps."""

    traj: JointTrajectory | None = None  # what the robot runs now (absolute start_ns)
    traj_end_ns: int = 0
    close_at_ns: int = 0
    close_sent: bool = False
    grasped: bool = False
    look_at_ns: int = 0  # camera, hole estimator and tracker on from then (the observation leg's start; 0: grasp)
    looking: bool = False  # they are on
    spliced: bool = False
    replans: int = 0
    t_observ_ns: int = 0
    T_base_hole: np.ndarray | None = None
    T_tcp_obj: np.ndarray | None = None
    R_hole_obj: np.ndarray | None = None
    z_end_ns: int = 0
    descent_end_ns: int = 0  # the Z's descent at the estimated hole centre ends (release_after_descent)
    inside_count: int = 0
    release_ns: int = 0
    released: bool = False  # the gripper opened on the sample
    verified: bool = False  # the held sample was verified in the hole (paper order)
    verify_from_ns: int = 0  # object poses stamped before this are not used to verify
    replan_ms: float = 0.0
    returning: bool = False  # on the free path back to the start (cycles after the first)
    depart: tuple | None = None  # (times s, joint states) of the straight lift that precedes the path to the start
    tails: dict = dataclasses.field(default_factory=dict)  # hole stamp -> spliced tail from the local replanner
    answers: dict = dataclasses.field(default_factory=dict)  # hole stamp -> its pbd.ReplanResult
    holes: dict = dataclasses.field(default_factory=dict)  # hole stamp -> T_base_hole (found estimates)
    checks: list = dataclasses.field(default_factory=list)


class TaskMachine:
    """See the module docstring. Feed it with the ``on_*`` methods; each returns a list of ``(output, message)``.

    ``ik``: Cartesian -> joint conversion for the Z motion (:func:`kinematics_ik`); without it the align step
    fails with a clear reason. ``skill``: a skill in hand (e.g. loaded from a file): the machine starts in
    ``ready``. ``history`` lists every transition ``(stamp_ns, state, reason)``; ``results`` one dict per
    executed cycle (success, reason, cycle_s, replan_ms, lateral_m, depth_m)."""

    def __init__(self, params: MasterParams = MasterParams(), ik: IK | None = None, skill: Skill | None = None,
                 name: str | None = None, observer: Observer | None = None):
        self.p = params
        self.ik = ik
        self.observer = observer
        self.sample_heights: dict[str, float] = {}  # object name -> height [m] (the cell description's samples)
        self._obs_cache: tuple | None = None  # (skill, observation leg or None, why)
        self._extra = None  # this cycle's observation legs appended to the transport (times from its end, P, V)
        self.state = "idle"
        self.reason = ""
        self.skill: Skill | None = skill
        self.skill_name = name or params.skill_name
        self.now_ns = 0
        self.q = None
        self.qd = None
        self.joint_names: list[str] = []
        self.method = ""
        self.cycle = 0
        self.cycles = 0
        self.command_id = ""
        self.auto = False
        self.demo: DemoView | None = None
        self.segments = []
        self.run = _Run()
        self.history: list[tuple[int, str, str]] = []
        self.results: list[dict] = []
        self._out: list = []
        self._entered_ns = 0
        self._cycle_start_ns = 0
        self._req_seq = 0
        self._pending: tuple[str, str, int] | None = None  # (request_id, kind, deadline_ns)
        self._enabled = {"demo": False, "camera": False, "hole": False, "tracker": False}
        self._last: dict[str, int | None] = {s: None for s in SOURCES}
        self._needed_since: dict[str, int | None] = {s: None for s in SOURCES}
        self._stale: set[str] = set()
        self._status: RobotStatus | None = None
        self._own_stop = ""
        self._awaiting: dict[str, tuple[int, int]] = {}  # command kind -> the robot's (accepted, rejected) then
        self._ee: deque = deque(maxlen=64)  # (stamp_ns, T_base_tcp)
        self._hole: HoleEstimate | None = None
        self._obj: tuple[int, np.ndarray, np.ndarray] | None = None  # (stamp, T_tcp_obj, T_base_obj)
        self._gripper: GripperState | None = None
        self._points: tuple | None = None  # (stamp_ns, (N, 3) points in base) from the camera, while verifying
        if skill is not None:
            self.state = "ready"

    # ================================================================ inputs
    def _begin(self, stamp_ns: int | None = None) -> None:
        self._out = []
        if stamp_ns is not None and stamp_ns > self.now_ns:
            self.now_ns = int(stamp_ns)

    def on_command(self, cmd: TaskCommand) -> list:
        self._begin(cmd.header.stamp_ns)
        c = cmd.command
        idle = self.state in ("idle", "ready", "done", "failed")
        if c == "status":
            self._say(self.reason or "status requested")
        elif c == "abort":
            if idle:
                self._say(f"abort ignored: nothing running ({self.state})")
            else:
                self._fail(f"aborted by command{': ' + cmd.reason if cmd.reason else ''}")
        elif not idle:
            self._say(f"command {c!r} refused: busy in {self.state} (abort first)")
        elif c == "reset":
            self.run = _Run()
            self._go("ready" if self.skill is not None else "idle", "reset by command")
        elif c == "teach":
            if cmd.method not in METHODS:
                self._say(f"teach refused: method must be one of {METHODS}, got {cmd.method!r}")
            else:
                self.command_id, self.method, self.auto, self.cycles = cmd.id, cmd.method, cmd.auto, cmd.cycles
                self.demo, self.segments = None, []
                self._go("teach", f"teaching by {cmd.method}")
                self._enable("demo", True, cmd.method, "teaching")
        elif c == "optimise":
            if self.demo is None and self.skill is None:
                self._say("optimise refused: no demonstration (teach first)")
            else:
                if self.demo is None:
                    self.demo, self.segments = self.skill.demonstration, list(self.skill.segments)
                self.command_id, self.auto = cmd.id, False
                self._start_optimise("re-optimising the demonstration")
        elif c in ("execute", "run"):
            if self.skill is None:
                self._say(f"{c} refused: no skill (teach, or run with a skill file)")
            else:
                self.command_id, self.cycles, self.cycle = cmd.id, cmd.cycles, 0
                self._begin_cycle(f"{c}: {cmd.cycles} cycle(s)")
        return self._out

    def on_demonstration(self, demo: DemoView) -> list:
        self._begin(demo.stamp_ns)
        if self.state != "teach":
            self._say(f"demonstration ignored: not teaching ({self.state})")
            return self._out
        problems = demo.problems()
        if demo.method != self.method:
            problems.append(f"method {demo.method!r} is not the one asked for ({self.method!r})")
        if problems:
            self._fail("demonstration unusable: " + "; ".join(problems))
            return self._out
        self.demo = demo
        self._enable("demo", False, "", "demonstration received")
        self._start_optimise(f"demonstration of {len(demo.times)} samples, taught in {demo.teach_time_s:.2f} s")
        return self._out

    def on_plan_result(self, res: PlanResult) -> list:
        self._begin()
        if self._pending is None or res.request_id != self._pending[0]:
            self._say(f"plan result {res.request_id!r} ignored: not the one awaited")
            return self._out
        kind = self._pending[1]
        self._pending = None
        if not res.success:
            self._fail(f"{kind} failed: {res.reason or 'no reason given'}")
        elif kind == "optimise":
            self._optimised(res)
        elif kind == "move":
            tr = res.trajectories[0] if res.trajectories else None
            if tr is not None and self.run.depart is not None:
                tr = _after_depart(self.run.depart, tr)
            if self._send_motion(tr, "path back to the start"):
                self._say(f"cycle {self.cycle + 1}/{self.cycles}: returning to the start", transition=False)
        return self._out

    def on_replan_result(self, res: ReplanResult) -> list:
        """The local replanner's answer to a hole estimate (``request_id``: the estimate's stamp)."""
        self._begin()
        r = self.run
        first = self.state == "observe_hole"
        if not (first or (self.state == "execute" and r.spliced and self.now_ns < r.traj_end_ns)):
            return self._out  # not approaching the hole (or already there): nothing of the replanner is used
        if not res.success:
            if first:
                self._fail(f"local replanning failed: {res.reason or 'no reason given'}")
            else:  # the tail spliced before still leads to an earlier estimate of the hole
                self._say(f"local replan for a moved estimate failed, keeping the spliced tail: {res.reason}",
                          transition=False)
            return self._out
        r.answers[res.request_id] = res
        self._relay(res.request_id)
        return self._out

    def on_replan_trajectory(self, tr: JointTrajectory) -> list:
        """A spliced tail from the local replanner (header stamp: the hole estimate it goes to); relayed to the
        robot once its pbd.ReplanResult is in."""
        self._begin()
        r = self.run
        if self.state in ("observe_hole", "execute") and r.grasped and not r.returning:
            r.tails[str(tr.header.stamp_ns)] = tr
            self._relay(str(tr.header.stamp_ns))
        return self._out

    def on_joint_states(self, js: JointState) -> list:
        self._begin(js.header.stamp_ns)
        self._heard("robot", js.header.stamp_ns)
        self.q, self.qd = np.asarray(js.position, float), np.asarray(js.velocity, float)
        self.joint_names = list(js.name)
        self._step()
        return self._out

    def on_ee_pose(self, msg: PoseStamped) -> list:
        self._begin(msg.header.stamp_ns)
        self._ee.append((msg.header.stamp_ns, msg.pose.matrix()))
        return self._out

    def on_gripper_state(self, msg: GripperState) -> list:
        self._begin(msg.header.stamp_ns)
        self._gripper = msg
        self._step()
        return self._out

    def on_status(self, st: RobotStatus) -> list:
        self._begin(st.header.stamp_ns)
        prev, self._status = self._status, st
        self._heard("robot", st.header.stamp_ns)
        kind = st.last_command
        if kind in self._awaiting:  # the answer to our command: the robot's counters moved past their values then
            acc, rej = self._awaiting[kind]
            if st.commands_accepted + st.commands_rejected > acc + rej:
                del self._awaiting[kind]
                if not st.accepted and st.commands_rejected > rej:
                    self._fail(f"robot refused the {kind} command: {st.detail}")
                    return self._out
        new_stop = prev is not None and st.stopped and (not prev.stopped or st.reason != prev.reason)
        if new_stop and not (self._own_stop and st.reason == self._own_stop) \
                and (self.state in _MOVING or self.state == "teach"):
            self._fail(f"robot stopped by itself: {st.reason or 'no reason given'}")
        return self._out

    def on_camera(self, stamp_ns: int) -> list:
        """A camera heartbeat (e.g. camera_info) stamped ``stamp_ns``."""
        self._begin(stamp_ns)
        self._heard("camera", stamp_ns)
        return self._out

    def on_hole(self, msg: HoleEstimate) -> list:
        self._begin(msg.header.stamp_ns)
        self._heard("hole", msg.header.stamp_ns)
        if self._enabled["hole"]:
            self._hole = msg
        self._step()
        return self._out

    def on_object_pose(self, msg: ObjectPose) -> list:
        self._begin(msg.header.stamp_ns)
        self._heard("tracker", msg.header.stamp_ns)
        if msg.tracking and msg.fitness >= self.p.tracker_min_fitness:
            T = msg.pose.matrix()
            T_base_tcp = self._ee_at(msg.header.stamp_ns)
            if T_base_tcp is not None:
                if (msg.header.frame_id or "tcp") == "base":
                    self._obj = (msg.header.stamp_ns, inv_T(T_base_tcp) @ T, T)
                else:  # in the gripper (TCP) frame
                    self._obj = (msg.header.stamp_ns, T, T_base_tcp @ T)
        self._step()
        return self._out

    def on_skill_refused(self, why: str, cmd: TaskCommand) -> list:
        """A run command whose skill file could not be loaded: say why, change nothing."""
        self._begin(cmd.header.stamp_ns)
        self._say(f"{cmd.command} refused: {why}")
        return self._out

    def on_stale(self, source: str) -> list:
        """The runtime saw no message of ``source`` (one of :data:`SOURCES`) within its input timeout: its node
        died or its sensor stopped. Fails (robot stopped) if the current state needs it."""
        self._begin()
        self._stale.add(source)
        self._supervise()
        return self._out

    # ================================================================ the step
    def _step(self) -> None:
        if self._supervise():
            return
        s, now, r, p = self.state, self.now_ns, self.run, self.p
        if self._pending is not None and now > self._pending[2]:
            rid, kind, _ = self._pending
            self._pending = None
            self._fail(f"{kind} request {rid} timed out: no answer within {p.plan_timeout_s:g} s (planner dead?)")
            return
        if s == "teach" and now - self._entered_ns > to_ns(p.teach_timeout_s):
            self._fail(f"no demonstration within {p.teach_timeout_s:g} s")
        elif s == "execute" and r.returning:
            if self._at_rest_after(r.traj_end_ns):  # at the start: the next cycle (the disk turns first)
                self._start_cycle(f"cycle {self.cycle + 1}/{self.cycles}: at the start")
        elif s in ("execute", "observe_hole", "replan") and not self._grasp_step():
            pass
        elif s == "execute":
            if r.spliced:
                if self._at_rest_after(r.traj_end_ns) and self._fresh_obj() is not None:
                    self._start_align()
            elif r.traj_end_ns and now > r.traj_end_ns + to_ns(p.hole_wait_s):
                if r.t_observ_ns:
                    self._fail(f"no spliced tail from the local replanner by {p.hole_wait_s:g} s after the "
                               f"transport (replanner dead?): not going to the hole without one")
                else:
                    why = ("hole estimator found no hole" if self._hole is not None and not self._hole.found else
                           "no fresh hole estimate")
                    self._fail(f"{why} before the insertion: not guessing the hole")
            elif r.looking and self._fresh_hole() is not None and self._hole.header.stamp_ns > r.t_observ_ns:
                h = self._hole
                r.t_observ_ns = h.header.stamp_ns
                self._go("observe_hole", f"hole found ({h.message or h.reason or 'estimate'}, {h.views} view(s)): "
                                         f"the local replanner splices the tail")
        elif s == "observe_hole":
            if now > self._entered_ns + to_ns(p.replan_timeout_s):  # it answers only when the goal moved: ask anew
                self._emit("plan", self._plan())
                self._go("execute", f"no tail from the local replanner within {p.replan_timeout_s:g} s of the "
                                    f"estimate: asking it again")
        elif s == "align":
            if p.release_first and p.release_after_descent and r.descent_end_ns and now >= r.descent_end_ns:
                self._own_stop = "master: descent done, releasing over the estimated hole"
                self._emit("stop", Stop(header=header(now), reason=self._own_stop))
                r.z_end_ns = now
                self._release("descent at the estimated hole centre done: releasing the sample there")
            elif self._inside_now(p.min_insert_depth):  # the held sample dropped into the hole: stop the search
                self._own_stop = "master: sample inside the hole, Z motion stopped"
                self._emit("stop", Stop(header=header(now), reason=self._own_stop))
                r.z_end_ns = now
                if p.release_first:
                    self._release(f"sample dropped into the hole during the Z: {r.checks[-1].text}")
                else:
                    self._go("verify", "sample detected within the hole's edges during the Z")
                    self._verify()
            elif self._at_rest_after(r.z_end_ns):
                if p.release_first:
                    self._release("Z motion done")
                else:
                    self._go("verify", "Z motion done")
        elif s == "verify":
            self._verify()
        elif s == "release":
            g = self._gripper
            if g is not None and g.opening >= p.release_opening and g.header.stamp_ns >= r.release_ns:
                if r.verified:
                    self._cycle_done()
                else:
                    r.released, r.inside_count = True, 0
                    r.verify_from_ns = now + to_ns(p.release_settle_s)
                    lift = self._lift() if p.verify_lift > 0 else None
                    if lift is False:
                        return
                    if lift is not None:
                        r.verify_from_ns = max(r.verify_from_ns, r.traj_end_ns + to_ns(p.release_settle_s))
                    self._go("verify", "released: verifying the sample in the hole"
                             + (f" (gripper {p.verify_lift * 1e3:.0f} mm up first, the camera looking)"
                                if lift is not None else ""))
            elif now > r.release_ns + to_ns(p.release_timeout_s):
                self._fail("gripper did not open to release the sample")

    def _lift(self):
        """After the release: the open gripper straight up by ``verify_lift`` (the camera then sees the released
        sample beyond its Min-Z). The trajectory sent (True-ish), or False when it failed (failed already)."""
        p, T_now = self.p, (self._ee[-1][1] if self._ee else None)
        try:
            if self.ik is None or T_now is None:
                raise ValueError("no inverse kinematics or no TCP pose")
            T_up = T_now.copy()
            T_up[2, 3] += p.verify_lift
            t, T = straight_line(T_now, T_up, p.approach_speed, p.z_rate_hz)
            q = self.ik(T[1:], self.q)
        except ValueError as e:
            self._fail(f"lift after the release: {e}")
            return False
        tr = JointTrajectory(header=header(self.now_ns, "base"), joint_names=list(self.joint_names), start_ns=0,
                             times=t, positions=np.vstack([self.q, q]))
        return True if self._send_motion(tr, "lift after the release") else False

    def on_points(self, stamp_ns: int, points_base) -> list:
        """The camera's points in base (stamp ``stamp_ns``): used to verify a released sample (see
        :meth:`wants_points`)."""
        self._begin(stamp_ns)
        self._points = (int(stamp_ns), points_base)
        self._step()
        return self._out

    def wants_points(self) -> bool:
        """Whether camera points are of use now (verifying a released sample)."""
        return self.state == "verify" and self.run.released

    def _released_now(self) -> bool:
        """Check the newest camera points (not before ``verify_from_ns``) around the hole, once per frame."""
        r, p, pts = self.run, self.p, self._points
        if pts is None or r.T_base_hole is None or pts[0] < r.verify_from_ns or \
                (r.checks and r.checks[-1].stamp_ns >= pts[0]):
            return False
        c = released_in_hole(pts[1], r.T_base_hole, p.hole_radius, p.sample_radius, self._sample_height(),
                             p.lateral_margin)
        r.checks.append(_Check(pts[0], c.inside, c.lateral, c.depth, c.text))
        r.inside_count = r.inside_count + 1 if c.inside else 0
        return c.inside

    def _verify(self) -> None:
        r, p = self.run, self.p
        if r.released and p.verify_lift > 0:
            ok = self._released_now()
        else:
            ok = self._inside_now(p.released_min_depth if r.released else p.min_insert_depth)
        if ok and r.inside_count >= p.verify_samples:
            if r.released:
                self._cycle_done()
            else:
                r.verified = True
                self._release(f"insertion verified: {r.checks[-1].text}")
        elif self.now_ns > max(self._entered_ns, r.verify_from_ns) + to_ns(p.verify_timeout_s):
            last = next((c.text for c in reversed(r.checks) if c.stamp_ns >= r.verify_from_ns), "no object pose")
            self._fail(f"insertion not verified within {p.verify_timeout_s:g} s: {last}")

    def _grasp_step(self) -> bool:
        """Close the gripper at the demonstrated grasp, confirm it holds; False if that failed."""
        r, now = self.run, self.now_ns
        if not r.close_sent and r.close_at_ns and now >= r.close_at_ns:
            r.close_sent = True
            self._awaiting["gripper"] = self._counts()
            self._emit("gripper", GripperCommand(header=header(now), action="close"))
            self._say("grasp: closing the gripper", transition=False)
        elif r.close_sent and not r.grasped:
            g = self._gripper
            if g is not None and g.grasped and g.header.stamp_ns >= r.close_at_ns:
                r.grasped = True
                self._say(f"grasped {g.object or 'the sample'}", transition=False)
                if not r.look_at_ns:
                    self._look("sample grasped")
            elif now > r.close_at_ns + to_ns(self.p.grasp_timeout_s):
                self._fail("grasp failed: the gripper reports no object held")
                return False
        if r.grasped and not r.looking and r.look_at_ns and now >= r.look_at_ns:
            self._look("transport done: moving to the observation pose")
        return True

    def _look(self, why: str) -> None:
        self.run.looking = True
        self._enable("camera", True, "", f"{why}: observing the hole")
        self._enable("hole", True, "", f"{why}: observing the hole")
        self._enable("tracker", True, "", f"{why}: tracking the sample in hand")

    # ================================================================ supervision
    def _required(self) -> set[str]:
        s, r, req = self.state, self.run, set()
        if s in _MOVING or s == "teach":
            req.add("robot")
        if s in ("execute", "observe_hole", "replan") and r.looking and not (r.spliced or r.returning):
            req |= {"camera", "hole"}
        if s in ("observe_hole", "replan", "align", "verify") or (s == "execute" and r.looking):
            req |= {"camera", "tracker"}
            if r.released and self.p.verify_lift > 0:  # the points verify; the tracker follows only a held sample
                req.discard("tracker")
        return req

    def _timeout_ns(self, src: str) -> int:
        return to_ns({"robot": self.p.robot_timeout_s, "camera": self.p.camera_timeout_s,
                      "hole": self.p.hole_timeout_s, "tracker": self.p.tracker_timeout_s}[src])

    def _supervise(self) -> bool:
        """Fail (True) if a source the state needs is stale: reported by the runtime, or silent (sim time)."""
        req = self._required()
        for src in SOURCES:
            if src not in req:
                self._needed_since[src] = None
                continue
            if self._needed_since[src] is None:  # needed from now: a node switched on gets its grace period
                self._needed_since[src] = self.now_ns
                if src != "robot":
                    self._stale.discard(src)  # quiet while switched off is no fault
            if src in self._stale:
                self._fail(f"{src} stale: its node stopped publishing (died?)")
                return True
            grace = 0 if src == "robot" else to_ns(self.p.startup_grace_s)
            last = self._last[src]
            ref = self._needed_since[src] + grace
            if last is not None and (src == "robot" or last > ref):
                ref = last
            if self.now_ns - ref > self._timeout_ns(src):
                age = f"{(self.now_ns - last) * 1e-9:.2f} s ago" if last is not None else "never"
                self._fail(f"{src} stale: last message {age} (timeout {self._timeout_ns(src) * 1e-9:g} s)")
                return True
        return False

    def _heard(self, src: str, stamp_ns: int) -> None:
        self._last[src] = max(self._last[src] or 0, int(stamp_ns))
        self._stale.discard(src)

    # ================================================================ phases
    def _start_optimise(self, why: str) -> None:
        self._go("optimise", why)
        rid = self._next_id("optimise")
        self._pending = (rid, "optimise", self.now_ns + to_ns(self.p.plan_timeout_s))
        self._emit("plan_request", plan_request(self.demo, rid, self.now_ns, seed=self.p.plan_seed,
                                                planner=self.p.planner))

    def _optimised(self, res: PlanResult) -> None:
        d = self.demo
        kinds = list(res.segment_kinds)
        missing = [k for k in ("grasp_approach", "transport", "alignment_insertion") if k not in kinds]
        if missing:
            self._fail(f"optimise result unusable: no {', '.join(missing)} segment (segments: {kinds})")
            return
        try:
            times, positions, velocities, segs, ends = chain(res, {"grasp_approach": self.p.grasp_dwell_s})
            events = [GripperEventView(ends["grasp_approach"], "close", d.opening_grasp),
                      GripperEventView(ends["alignment_insertion"], "open", 0.0)]
            self.skill = Skill(
                name=self.skill_name, method=d.method, demonstration=d, segments=segs,
                joint_names=list(res.path.joint_names or res.trajectories[0].joint_names), times=times,
                positions=positions, velocities=velocities, events=events, T_base_grasp=d.T_base_grasp, T_base_target=d.T_base_target,
                T_base_hole_taught=d.T_base_hole, teach_time_s=d.teach_time_s,
                demo_tcp_length=res.demo_tcp_length, tcp_length=res.path.tcp_length,
                planning_time_s=res.path.planning_time_s,
                params={"master": dataclasses.asdict(self.p), "planner": {"planner": res.path.planner}})
        except ValueError as e:
            self._fail(f"optimise result unusable: {e}")
            return
        self.segments = segs
        self._emit("skill", self.skill)
        self._go("ready", f"skill ready: TCP path {res.demo_tcp_length:.3f} m demonstrated, "
                          f"{res.path.tcp_length:.3f} m optimised")
        if self.auto:
            self.cycle = 0
            self._begin_cycle(f"auto: executing {self.cycles} cycle(s)")

    def _start_cycle(self, why: str) -> None:
        """Turn the disk to a new angle, hand the skill's plan to the local replanner and the taught hole to the
        hole estimator, send the optimised path up to the transport's end (the local replanner splices its tail
        to the observed hole) and time the grasp."""
        sk = self.skill
        if self.q is None:
            self._fail("no joint state from the robot: cannot start")
            return
        self.cycle += 1
        self.run = _Run()
        self._hole, self._obj = None, None
        self._cycle_start_ns = self.now_ns
        h = header(self.now_ns, "base")
        if self.p.turn_disk:
            self._emit("cycle", Scalar(header=h, value=0.0, unit="random"))
        T_hole = sk.T_base_hole_taught if sk.T_base_hole_taught is not None else sk.T_base_target
        k = next(g.end for g in sk.segments if g.kind == "transport") + 1
        times, positions = sk.times[:k].copy(), sk.positions[:k].copy()
        velocities = None if sk.velocities is None else sk.velocities[:k].copy()
        self._extra, how = self._observation_legs(positions[-1], T_hole)
        start = self.now_ns + to_ns(self.p.start_lead_s)
        if self._extra is not None:
            te, Pe, Ve = self._extra
            self.run.look_at_ns = start + to_ns(float(times[-1]))
            times, positions = np.r_[times, times[-1] + te], np.vstack([positions, Pe])
            velocities = None if velocities is None else np.vstack([velocities, Ve])
        self._emit("plan", self._plan())
        self._emit("hole_target", PoseStamped(header=h, child_frame_id="hole", pose=Pose.from_matrix(T_hole)))
        tr = JointTrajectory(header=h, joint_names=list(sk.joint_names), start_ns=start,
                             times=times, positions=positions, velocities=velocities)
        self._go("execute", f"{why}; {how}")
        free = sk.demonstration.opening_free or self.p.free_opening
        self._emit("gripper", GripperCommand(header=h, action="position", position=free))  # as planned
        if self._send_motion(tr, "optimised path"):
            self.run.close_at_ns = start + to_ns(sk.t_close)

    def _plan(self) -> PlanResult:
        """The skill's plan for the local replanner, its transport ending with this cycle's observation legs."""
        return skill_plan(self.skill, self.now_ns, self._extra)

    def _observation_legs(self, q_end: np.ndarray, T_hole: np.ndarray):
        """``((times from the transport's end (k,) s, positions (k, n), velocities (k, n)), why)``: to the
        observation pose, the dwell, and back to the transport's end (the local replanner's old goal; it splices
        the tail to the observed hole from the dwell on); ``(None, why)`` without an observer or a pose."""
        sk, p = self.skill, self.p
        if not p.observe or self.observer is None:
            return None, "observing the hole from the transport's end"
        if self._obs_cache is None or self._obs_cache[0] is not sk:
            d = sk.demonstration
            try:
                leg = self.observer(q_end, T_hole, d.object, d.T_tcp_object, d.opening_grasp)
                self._obs_cache = (sk, leg, "")
            except ValueError as e:
                self._obs_cache = (sk, None, str(e))
        _, leg, err = self._obs_cache
        if leg is None:
            return None, f"observing the hole from the transport's end ({err})"
        vp, t, P, V = leg
        t1 = t[-1] + p.observe_dwell_s
        te = np.r_[t[1:], t1, t1 + t[1:]]
        Pe = np.vstack([P[1:], P[-1:], P[::-1][1:]])
        Ve = np.vstack([V[1:], np.zeros_like(V[:1]), -V[::-1][1:]])
        return (te, Pe, Ve), (f"observing the hole from {vp.distance:.2f} m (image row {vp.v_frac:.2f}) after "
                              f"the transport: {t[-1]:.2f} s there, {p.observe_dwell_s:g} s dwell")

    def _start_align(self) -> None:
        """The goal corrected by the in-hand pose: a straight approach from the tail's end to the Z's first pose
        above the estimated hole (the newest found estimate), then the Z in the hole plane."""
        r, p, sk = self.run, self.p, self.skill
        h, obj = self._fresh_hole(), self._fresh_obj()
        T_base_hole = h.pose.matrix() if h is not None else r.T_base_hole
        self._enable("hole", False, "", "hole fixed for the Z motion")
        if T_base_hole is None:
            self._fail("no hole estimate to align to: not guessing the hole")
            return
        # object orientation relative to the hole as demonstrated (relative to the taught hole when known, else
        # the demonstrated orientation in base kept)
        R_ref = sk.T_base_hole_taught[:3, :3] if sk.T_base_hole_taught is not None else T_base_hole[:3, :3]
        r.R_hole_obj = R_ref.T @ sk.T_base_target[:3, :3]
        r.T_base_hole, r.T_tcp_obj = T_base_hole, obj[1]
        try:
            if self.ik is None:
                raise ValueError("no inverse kinematics given to the master")
            zm = z_motion(p.zspec, r.T_base_hole, r.R_hole_obj, r.T_tcp_obj, self._sample_height())
            T_now = self._ee[-1][1] if self._ee else None
            if T_now is None:
                raise ValueError("no TCP pose from the robot")
            ta, Ta = straight_line(T_now, zm.T_base_tcp[0], p.approach_speed, p.z_rate_hz)
            q = self.ik(np.concatenate([Ta[1:], zm.T_base_tcp]), self.q)
        except ValueError as e:
            self._fail(f"Z motion: {e}")
            return
        times = np.r_[ta, zm.times + ta[-1] + 1.0 / p.z_rate_hz]
        # start_ns 0: on arrival. The robot rests at the tail's end, so no splice time is needed, and the IK above
        # may take longer than start_lead_s of sim time on a loaded machine (a start in the past is refused)
        tr = JointTrajectory(header=header(self.now_ns, "base"), joint_names=list(self.joint_names),
                             start_ns=0, times=times, positions=np.vstack([self.q, q]))
        lat = np.linalg.norm((obj[2][:3, 3] - T_base_hole[:3, 3])[:2])
        self._go("align", f"approach {ta[-1]:.2f} s to above the hole (sample {lat * 1e3:.1f} mm off its axis), "
                          f"then the Z in the hole plane: +-{p.z_amplitude * 1e3:.1f} mm over "
                          f"{zm.times[-1]:.2f} s")
        if self._send_motion(tr, "Z motion"):
            r.z_end_ns = r.traj_end_ns
            r.descent_end_ns = self.now_ns + to_ns(float(ta[-1]) + 1.0 / p.z_rate_hz + p.z_descent_s + 0.2)

    def _relay(self, rid: str) -> None:
        """Send the local replanner's tail for hole estimate ``rid`` to the robot once both its answer and its
        trajectory are in (in either order)."""
        r, p = self.run, self.p
        if rid not in r.answers or rid not in r.tails:
            return
        res, tail = r.answers.pop(rid), r.tails.pop(rid)
        if tail.start_ns < self.now_ns + to_ns(p.start_lead_s):  # late: the robot is past the splice point
            v0 = np.zeros(1) if tail.velocities is None else np.abs(tail.velocities[0])
            if self._at_rest_after(r.traj_end_ns) and np.max(np.abs(tail.positions[0] - self.q)) < 1e-3 \
                    and v0.max() < 1e-6:  # a tail from where the robot rests can start at any time
                tail = dataclasses.replace(tail, start_ns=self.now_ns + to_ns(p.start_lead_s))
            else:
                self._emit("plan", self._plan())  # the replanner starts afresh
                why = (f"tail for estimate {rid} arrived late (start {tail.start_ns * 1e-9:.3f} s, now "
                       f"{self.now_ns * 1e-9:.3f} s): not spliced, asking the local replanner again")
                if self.state == "observe_hole":
                    self._go("execute", why)
                else:
                    self._say(why, transition=False)
                return
        if r.replans >= p.max_replans:
            self._say(f"spliced tail for estimate {rid} not sent: {p.max_replans} tails this cycle already",
                      transition=False)
            return
        r.replans += 1
        r.replan_ms = res.plan_time_s * 1e3
        h = self._hole
        if h is not None and str(h.header.stamp_ns) == rid:
            r.T_base_hole = h.pose.matrix()
        self._go("replan", f"local replanner: tail from {res.start_ns * 1e-9:.3f} s "
                           f"({res.plan_time_s * 1e3:.1f} ms{', fallback' if res.fallback else ''})")
        if self._send_motion(tail, "spliced tail"):
            r.spliced = True
            self._go("execute", f"spliced tail to the observed hole (tail {r.replans} of this cycle)")

    def _release(self, why: str) -> None:
        r = self.run
        r.release_ns = self.now_ns
        self._go("release", why)
        self._awaiting["gripper"] = self._counts()
        self._emit("gripper", GripperCommand(header=header(self.now_ns), action="open"))

    def _cycle_done(self) -> None:
        r = self.run
        c = r.checks[-1]
        self.results.append({"cycle": self.cycle, "success": True, "reason": c.text,
                             "cycle_s": (self.now_ns - self._cycle_start_ns) * 1e-9, "replan_ms": r.replan_ms,
                             "lateral_m": c.lateral, "depth_m": c.depth})
        for src in ("tracker", "camera"):
            self._enable(src, False, "", "cycle done")
        self._go("done", f"cycle {self.cycle}/{self.cycles}: sample inserted and released")
        if self.cycle < self.cycles:  # a free path back to the start, then the disk turns to a new angle
            self._to_start(f"cycle {self.cycle + 1}/{self.cycles}: planning the path back to the start")

    def _begin_cycle(self, why: str) -> None:
        """The next cycle, from the skill's start: the robot goes there first when it stands elsewhere."""
        if self.q is None:
            self._fail("no joint state from the robot: cannot start")
        elif np.max(np.abs(self.q - self.skill.positions[0])) > self.p.start_tolerance:
            self._to_start(f"{why}: planning the path to the skill's start")
        else:
            self._start_cycle(why)

    def _to_start(self, why: str) -> None:
        # after a verified cycle the open gripper already rose verify_lift above the released sample
        lifted = self.run.released and self.p.verify_lift >= self.p.depart_lift
        self.run = _Run(returning=True)
        self._go("execute", why)
        q_from = self.q.copy()
        self.run.depart = None if lifted else self._depart()
        if self.run.depart is not None:
            q_from = self.run.depart[1][-1].copy()
        rid = self._next_id("move")
        self._pending = (rid, "move", self.now_ns + to_ns(self.p.plan_timeout_s))
        self._emit("plan_request", query_request(rid, self.now_ns, q_from, self.skill.positions[0].copy(),
                                                 seed=self.p.plan_seed))

    def _depart(self):
        """(times s, joint states) of the TCP straight up by ``depart_lift`` from where the robot stands, from
        rest to rest, or None (off, no pose or inverse kinematics, or the IK does not follow the line: then the
        planned path starts where the robot stands)."""
        p, T_now = self.p, (self._ee[-1][1] if self._ee else None)
        if p.depart_lift <= 0 or self.ik is None or T_now is None:
            return None
        free = getattr(self.observer, "free", None)  # the described cell's collision check (None: not checked)
        why = ""
        for lift in (p.depart_lift, p.depart_lift / 2, p.depart_lift / 4):  # the highest collision-free lift
            T_up = T_now.copy()
            T_up[2, 3] += lift
            try:
                t, T = straight_line(T_now, T_up, p.approach_speed * 2.0, p.z_rate_hz)
                Q = np.vstack([self.q, self.ik(T[1:], self.q)])
            except ValueError as e:
                why = str(e)
                continue
            if free is None or free(Q, p.free_opening):
                return np.asarray(t, float), Q
            why = f"a {lift * 1e3:.0f} mm lift collides"
        self._say(f"no straight lift before the path to the start ({why}): planning from here", transition=False)
        return None

    # ================================================================ helpers
    def _emit(self, output: str, msg) -> None:
        self._out.append((output, msg))

    def _go(self, state: str, reason: str) -> None:
        assert state in STATES, state
        prev, self.state, self.reason = self.state, state, reason
        self._entered_ns = self.now_ns
        self.history.append((self.now_ns, state, reason))
        self._emit("task_state", self._state_msg(reason, previous=prev))

    def _say(self, reason: str, transition: bool = True) -> None:
        """Publish the current state again (a status, a refused command, progress within a state)."""
        self._emit("task_state", self._state_msg(reason, detail="" if transition else "progress"))

    def _state_msg(self, reason: str, previous: str | None = None, detail: str = "") -> TaskState:
        s = self.state
        return TaskState(header=header(self.now_ns), state=s, previous=s if previous is None else previous,
                         phase=PHASE[s], reason=reason, detail=detail, progress=PROGRESS[s], cycle=self.cycle,
                         cycles=self.cycles, command_id=self.command_id)

    def _fail(self, reason: str) -> None:
        """Stop the robot in place (when it may be moving), switch perception off, go to ``failed``."""
        was = self.state
        if was == "failed":
            return
        if was in _MOVING or was == "teach":
            self._own_stop = f"master: {reason}"
            self._emit("stop", Stop(header=header(self.now_ns), reason=self._own_stop))
            if was in _MOVING:
                self.results.append({"cycle": self.cycle, "success": False, "reason": reason,
                                     "cycle_s": (self.now_ns - self._cycle_start_ns) * 1e-9,
                                     "replan_ms": self.run.replan_ms})
        self._pending = None
        for src, on in list(self._enabled.items()):
            if on:
                self._enable(src, False, "", "failed")
        self._go("failed", f"{reason} (in {was})")

    def _enable(self, src: str, on: bool, mode: str, reason: str) -> None:
        node = {"demo": self.p.demo_node, "camera": self.p.camera_node, "hole": self.p.hole_node,
                "tracker": self.p.tracker_node}[src]
        self._enabled[src] = on
        self._emit("enable", Enable(header=header(self.now_ns), node=node, enabled=on, mode=mode, reason=reason))

    def _next_id(self, kind: str) -> str:
        self._req_seq += 1
        return f"{kind}-{self._req_seq}"

    def _counts(self) -> tuple[int, int]:
        st = self._status
        return (st.commands_accepted, st.commands_rejected) if st is not None else (0, 0)

    def _send_motion(self, tr: JointTrajectory | None, what: str) -> bool:
        """Send ``tr`` to the robot (``start_ns`` absolute; 0 = now); False (and failed) if there is none."""
        if tr is None or len(tr.times) < 2:
            self._fail(f"{what}: no trajectory to send")
            return False
        start = tr.start_ns or self.now_ns  # 0: the robot starts it on arrival (at or after now)
        t = JointTrajectory(header=header(self.now_ns, "base"), joint_names=list(tr.joint_names), start_ns=tr.start_ns,
                            times=np.asarray(tr.times, float), positions=np.asarray(tr.positions, float),
                            velocities=tr.velocities)
        self.run.traj, self.run.traj_end_ns = t, start + to_ns(float(t.times[-1]))
        self._awaiting["trajectory"] = self._counts()
        self._own_stop = ""
        self._emit("trajectory", t)
        return True

    def _at_rest_after(self, end_ns: int) -> bool:
        return bool(end_ns and self.now_ns >= end_ns and self.qd is not None
                    and np.max(np.abs(self.qd)) < self.p.settle_speed)

    def _sample_height(self) -> float:
        """The held sample's height [m]: the cell description's for the skill's object, else ``sample_height``."""
        obj = self.skill.demonstration.object if self.skill is not None else ""
        return float(self.sample_heights.get(obj, self.p.sample_height))

    def _fresh_hole(self) -> HoleEstimate | None:
        h = self._hole
        if h is None or not h.found or self.now_ns - h.header.stamp_ns > to_ns(self.p.hole_max_age_s):
            return None
        return h

    def _fresh_obj(self):
        o = self._obj
        if o is None or self.now_ns - o[0] > to_ns(self.p.tracker_max_age_s):
            return None
        return o

    def _ee_at(self, stamp_ns: int) -> np.ndarray | None:
        if not self._ee:
            return None
        st = np.fromiter((s for s, _ in self._ee), np.int64, len(self._ee))
        return self._ee[int(np.argmin(np.abs(st - stamp_ns)))][1]

    def _inside_now(self, min_depth: float) -> bool:
        """Check the newest fresh object pose (not before ``verify_from_ns``) against the hole, once per pose;
        counts consecutive insides. ``min_depth``: how far below the hole plane the bottom must be [m]."""
        r, o, p = self.run, self._fresh_obj(), self.p
        if o is None or r.T_base_hole is None or o[0] < r.verify_from_ns or \
                (r.checks and r.checks[-1].stamp_ns >= o[0]):
            return False
        c = check_insertion(o[2], r.T_base_hole, p.hole_radius, p.sample_radius, self._sample_height(), p.lateral_margin,
                            min_depth, search_radius=p.z_amplitude * np.sqrt(2.0))
        r.checks.append(_Check(o[0], c.inside, c.lateral, c.depth, c.text))
        r.inside_count = r.inside_count + 1 if c.inside else 0
        return c.inside


PROGRESS = {"idle": 0.0, "teach": 0.1, "optimise": 0.3, "ready": 0.4, "execute": 0.5,
            "observe_hole": 0.6, "replan": 0.7, "align": 0.8, "verify": 0.9, "release": 0.95, "done": 1.0,
            "failed": 1.0}


@dataclasses.dataclass(frozen=True)
class _Check:
    stamp_ns: int
    inside: bool
    lateral: float
    depth: float
    text: str


def run_summary(results: list[dict]) -> dict:
    """The figures of a run (``pbd run SKILL --cycles N --json``) from :attr:`TaskMachine.results`: cycles,
    successes, success_rate, cycle_s_p50 / cycle_s_max (s, successful cycles, sim time), replan_ms_mean /
    replan_ms_p99 (wall time the replanner reported), failures (reasons)."""
    ok = [r for r in results if r["success"]]
    cyc = np.array([r["cycle_s"] for r in ok], float)
    rep = np.array([r["replan_ms"] for r in results if r.get("replan_ms")], float)
    return {"cycles": len(results), "successes": len(ok),
            "success_rate": len(ok) / len(results) if results else 0.0,
            "cycle_s_p50": float(np.median(cyc)) if len(cyc) else None,
            "cycle_s_max": float(cyc.max()) if len(cyc) else None,
            "replan_ms_mean": float(rep.mean()) if len(rep) else None,
            "replan_ms_p99": float(np.percentile(rep, 99)) if len(rep) else None,
            "failures": [r["reason"] for r in results if not r["success"]]}


def _after_depart(depart: tuple, tr: JointTrajectory) -> JointTrajectory:
    """The straight lift ``depart`` (times, joint states: rest to rest) followed by the planned trajectory ``tr``
    (from the lift's last state, at rest): one trajectory, continuous in position and velocity at the seam."""
    t_d, Q_d = depart
    t_p, Q_p = np.asarray(tr.times, float), np.asarray(tr.positions, float)
    times = np.concatenate([t_d, t_d[-1] + t_p[1:]])
    positions = np.vstack([Q_d, Q_p[1:]])
    velocities = None
    if tr.velocities is not None and len(tr.velocities):
        V_d = np.gradient(Q_d, t_d, axis=0)
        V_d[0] = V_d[-1] = 0.0
        velocities = np.vstack([V_d, np.asarray(tr.velocities, float)[1:]])
    return JointTrajectory(header=tr.header, joint_names=list(tr.joint_names), start_ns=tr.start_ns, times=times,
                           positions=positions, velocities=velocities)
