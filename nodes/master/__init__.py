"""master: the PbD master (paper IV, Fig. 4): the task's state machine and the supervisor that keeps the robot safe.

Consumes commands (``pbd.TaskCommand``), the robot's joint states, TCP pose, gripper state and status, a camera
heartbeat (camera_info), hole estimates, in-hand object poses, demonstrations and the planners' results.
Produces ``task_state`` on every transition (with the reason), robot commands (trajectory, gripper, stop, cycle),
``enable`` messages that switch the camera and perception on only in the phases that need them, plan and replan
requests, and skill files. The logic is :class:`nodes.master.machine.TaskMachine` (pure: no bus, no wall clock);
the Z motion and the insertion check are in :mod:`nodes.master.zmotion`, skill files in :mod:`nodes.master.skill`,
and what the master assumes of the planners and the demonstration node in :mod:`nodes.master.interfaces`.

The planners' messages are the real ones: ``plan_request`` (pbd.PlanRequest) to the global planner, its
``result`` back; the skill's plan (pbd.PlanResult) on ``plan`` to the local replanner, whose spliced tail
(``replan_trajectory``) the master relays to the robot when its ``replan_result`` says success (so the robot has
one commander and the replanner sees the tail as the running trajectory). ``pbd.Demonstration`` is found in the
schema registry by name (a build without it: the ``demonstration`` input takes raw samples and refuses them with
a clear log). The demonstrated hole (the planner's ``hole_pose``, the hole
estimator's target) is the cell description's hole nearest to the demonstrated object target (the disk stands at
its described angle while teaching).
"""

from __future__ import annotations

import logging
import os

import numpy as np

from pbd.contract import Input, Logic, NodeSpec, Output, RawSample
from schemas import (CameraInfo, Enable, GripperCommand, GripperState, HoleEstimate, JointState, JointTrajectory,
                     ObjectPose, PlanRequest, PlanResult, PointCloud, PoseStamped, ReplanResult, RobotStatus, Scalar, Stop,
                     TaskCommand, TaskState, registry)

from .interfaces import DemoView
from .machine import MasterParams, TaskMachine, kinematics_ik, run_summary
from .skill import Skill, SkillError, load, save

log = logging.getLogger("master")

_Demonstration = registry().get("pbd.Demonstration")

# the runtime's input names -> the sources the machine supervises
_SOURCE_OF = {"joint_states": "robot", "status": "robot", "camera_info": "camera", "hole": "hole",
              "object_pose": "tracker"}


class MasterLogic(Logic):
    """The shell around :class:`TaskMachine`: hands it the messages (a demonstration with its taught hole), loads
    and saves skills."""

    def __init__(self, params: MasterParams):
        super().__init__(params)
        ik = kinematics_ik(_kinematics(self.cell)) if self.cell is not None else None
        skill = None
        if params.skill_file and os.path.exists(params.skill_file):
            skill = load(params.skill_file)  # a bad file: SkillError at start, naming the file and the key
        self.m = TaskMachine(params, ik=ik, skill=skill, observer=_observer(self.cell, params))
        self._camera_poses: dict[int, np.ndarray] = {}  # stamp -> T_base_d435_optical (to put points in base)
        self._pending_points = None
        if self.cell is not None:  # the samples' seeded heights are part of the cell description
            self.m.sample_heights = dict(zip(self.cell.sample_body_names, map(float, self.cell.sample_heights)))

    def _publish(self, items: list) -> list:
        out = []
        for name, msg in items:
            if name == "skill":
                out += self._save(msg)
            else:
                out.append((name, msg))
        return out

    def _save(self, skill: Skill) -> list:
        path = self.params.skill_file
        if not path:
            return []
        try:
            save(skill, path)
        except OSError as e:
            log.error("could not save the skill to %s: %s", path, e)
            return []
        log.info("skill saved to %s", path)
        return []

    # ------------------------------------------------------------ inputs
    def on_command(self, msg: TaskCommand):
        if msg.command == "run" and msg.skill:
            try:
                self.m.skill = load(msg.skill)
            except SkillError as e:
                return self._publish(self.m.on_skill_refused(str(e), msg))
        return self._publish(self.m.on_command(msg))

    def on_joint_states(self, msg: JointState):
        return self._publish(self.m.on_joint_states(msg))

    def on_ee_pose(self, msg: PoseStamped):
        return self._publish(self.m.on_ee_pose(msg))

    def on_gripper_state(self, msg: GripperState):
        return self._publish(self.m.on_gripper_state(msg))

    def on_status(self, msg: RobotStatus):
        return self._publish(self.m.on_status(msg))

    def on_camera_info(self, msg: CameraInfo):
        return self._publish(self.m.on_camera(msg.header.stamp_ns))

    def on_points(self, msg: PointCloud):
        if not self.m.wants_points():
            return None
        T = self._camera_poses.get(int(msg.header.stamp_ns))
        if T is None:
            self._pending_points = msg
            return None
        P = np.asarray(msg.points, float) @ T[:3, :3].T + T[:3, 3]
        return self._publish(self.m.on_points(msg.header.stamp_ns, P))

    def on_camera_pose(self, msg: PoseStamped):
        st = int(msg.header.stamp_ns)
        self._camera_poses[st] = msg.pose.matrix()
        for old in sorted(self._camera_poses)[:-8]:
            del self._camera_poses[old]
        pend = self._pending_points
        if pend is not None and int(pend.header.stamp_ns) == st:
            self._pending_points = None
            return self.on_points(pend)
        return None

    def on_hole(self, msg: HoleEstimate):
        return self._publish(self.m.on_hole(msg))

    def on_object_pose(self, msg: ObjectPose):
        return self._publish(self.m.on_object_pose(msg))

    def on_demonstration(self, msg):
        if isinstance(msg, RawSample):
            log.error("demonstration of type %s refused: no pbd.Demonstration message type in this build", msg.type)
            return None
        demo = DemoView.from_message(msg)
        demo.T_base_hole = self.taught_hole(demo.T_base_target)
        return self._publish(self.m.on_demonstration(demo))

    def taught_hole(self, T_base_target: np.ndarray) -> np.ndarray | None:
        """The described cell's hole nearest to the demonstrated object target (None without a cell)."""
        if self.cell is None:
            return None
        holes = self.cell.hole_poses()  # at the described disk angle (the teaching happens before any turn)
        return holes[int(np.argmin(np.linalg.norm(holes[:, :2, 3] - T_base_target[:2, 3], axis=1)))].copy()

    def on_plan_result(self, msg: PlanResult):
        return self._publish(self.m.on_plan_result(msg))

    def on_replan_result(self, msg: ReplanResult):
        return self._publish(self.m.on_replan_result(msg))

    def on_replan_trajectory(self, msg: JointTrajectory):
        return self._publish(self.m.on_replan_trajectory(msg))

    def on_stale(self, input: str):
        src = _SOURCE_OF.get(input)
        return self._publish(self.m.on_stale(src)) if src else None


def _observer(cell, p: MasterParams):
    """The observation legs over the described cell (None without a cell or with ``observe`` off)."""
    if cell is None or not p.observe:
        return None
    from sim.camera import D435Params

    from .viewpoint import Observer, ViewSpec

    fx, fy, cx, cy, w, h = D435Params().intrinsics(p.camera_mode)
    d0 = ViewSpec()
    spec = ViewSpec(distances=tuple(dict.fromkeys((p.observe_distance, *d0.distances))),
                    v_fracs=tuple(dict.fromkeys((p.observe_row, *d0.v_fracs))), width=w, height=h, fy=fy, cy=cy)
    return Observer(cell, spec, max_speed=p.observe_speed)


def _kinematics(cell):
    from sim.kinematics import Kinematics

    return Kinematics(cell)


NODE = NodeSpec(
    name="master", logic=MasterLogic, params=MasterParams, needs_cell=True,
    inputs={
        "command": Input(TaskCommand, source="operator/command", policy="all", required=False,
                         doc="teach / optimise / execute / run / abort / status / reset"),
        # joint_states and status: a wall-time net for a dead sim, longer than a pipeline's pacing timeout (a paced
        # pipeline's sim may rightly wait that long for a slow paced node); a late robot in sim time is caught by
        # the machine (robot_timeout_s)
        "joint_states": Input(JointState, source="sim_robot/joint_states", policy="latest", timeout_s=12.0,
                              doc="the master's clock (sim time) and the robot's liveliness"),
        "ee_pose": Input(PoseStamped, source="sim_robot/ee_pose", policy="latest", queue=8,
                         doc="TCP in base, to put the in-hand pose in base"),
        "gripper_state": Input(GripperState, source="sim_robot/gripper_state", policy="latest"),
        "status": Input(RobotStatus, source="sim_robot/status", policy="all", timeout_s=12.0,
                        doc="command acks and refusals; stops the master did not ask for (unexpected contact)"),
        # the runtime's timeouts below are wall time: a net for a dead process, longer than a pipeline's pacing
        # timeout (a paced sim may rightly stand still that long waiting for a slow paced node, and then nothing
        # is published); a late sensor is caught in sim time by the machine (MasterParams *_timeout_s)
        "camera_info": Input(CameraInfo, source="depth_camera/camera_info", policy="latest", timeout_s=12.0,
                             required=False, doc="camera heartbeat (needed only while the camera is on)"),
        "hole": Input(HoleEstimate, source="hole_estimator/hole", policy="latest", timeout_s=12.0, required=False,
                      doc="hole estimate in base (Algorithm 1)"),
        "object_pose": Input(ObjectPose, source="tracker/object_pose", policy="latest", timeout_s=12.0,
                             required=False, doc="in-hand pose of the sample (gripper frame)"),
        "points": Input(PointCloud, source="depth_camera/points", policy="latest", queue=1, required=False,
                        doc="camera points (d435_optical): the released sample verified in the hole (verify_lift)"),
        "camera_pose": Input(PoseStamped, source="depth_camera/pose", policy="latest", queue=4, required=False,
                             doc="T_base_d435_optical, paired with points by stamp"),
        "demonstration": Input(_Demonstration, source="demonstration/demonstration", policy="all", required=False,
                               doc="pbd.Demonstration (demonstration branch)"),
        "plan_result": Input(PlanResult, source="global_planner/result", policy="all", required=False,
                             doc="the optimised demonstration or the path back to the start, same request id"),
        "replan_result": Input(ReplanResult, source="local_replanner/result", policy="all", required=False,
                               doc="what the local replanner did for a hole estimate (request id: its stamp)"),
        "replan_trajectory": Input(JointTrajectory, source="local_replanner/trajectory", policy="all",
                                   required=False, doc="the spliced tail, relayed to the robot"),
    },
    outputs={
        "task_state": Output(TaskState, doc="on every transition, with the reason"),
        "stop": Output(Stop, doc="to sim_robot/stop: hold in place, with the reason"),
        "trajectory": Output(JointTrajectory, doc="to sim_robot/trajectory"),
        "gripper": Output(GripperCommand, doc="to sim_robot/gripper"),
        "cycle": Output(Scalar, doc="to sim_robot/cycle: the disk stops at a new angle (unit 'random')"),
        "enable": Output(Enable, doc="switches the camera, perception and demonstration nodes per phase"),
        "plan_request": Output(PlanRequest, doc="to the global planner: optimise a demonstration, or a free path"),
        "plan": Output(PlanResult, doc="the skill's plan, to the local replanner at every cycle's start"),
        "hole_target": Output(PoseStamped, doc="the taught hole, to the hole estimator at every cycle's start"),
    },
)

__all__ = ["NODE", "MasterLogic", "MasterParams", "TaskMachine", "Skill", "SkillError", "load", "save",
           "kinematics_ik", "run_summary"]
