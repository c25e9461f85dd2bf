"""master: the PbD master (paper IV, Fig. 4): the task's state machine and the supervisor that keeps the robot safe.

Consumes commands (``pbd.TaskCommand``), the robot's joint states, TCP pose, gripper state and status, a camera
heartbeat (camera_info), hole estimates, in-hand object poses, demonstrations and the planners' results.
Produces ``task_state`` on every transition (with the reason), robot commands (trajectory, gripper, stop, cycle),
``enable`` messages that switch the camera and perception on only in the phases that need them, plan and replan
requests, and skill files. The logic is :class:`nodes.master.machine.TaskMachine` (pure: no bus, no wall clock);
the Z motion and the insertion check are in :mod:`nodes.master.zmotion`, skill files in :mod:`nodes.master.skill`,
and what the master assumes of the planners and the demonstration node in :mod:`nodes.master.interfaces`.

Interfaces not on this branch yet (see the report / interfaces module): ``pbd.Demonstration`` (demonstration
branch) and the planners' request/result messages (planning branch). The shell finds them in the schema registry
by name (``pbd.Demonstration``, ``pbd.PlanRequest``, ``pbd.PlanResult``, ``pbd.ReplanRequest``,
``pbd.ReplanResult``); without them those inputs take raw samples and refuse them with a clear log, and a plan
request fails the task with a clear reason, the robot held.
"""

from __future__ import annotations

import logging
import os

from pbd.contract import Input, Logic, NodeSpec, Output, RawSample
from schemas import (CameraInfo, Enable, GripperCommand, GripperState, HoleEstimate, JointState, JointTrajectory,
                     ObjectPose, PoseStamped, RobotStatus, Scalar, Stop, TaskCommand, TaskState, registry)

from .interfaces import DemoView, PlanResult, ReplanResult, from_message, to_message
from .machine import MasterParams, TaskMachine, kinematics_ik
from .skill import Skill, SkillError, load, save

log = logging.getLogger("master")

_REG = registry()
_Demonstration = _REG.get("pbd.Demonstration")
_PlanRequest, _PlanResult = _REG.get("pbd.PlanRequest"), _REG.get("pbd.PlanResult")
_ReplanRequest, _ReplanResult = _REG.get("pbd.ReplanRequest"), _REG.get("pbd.ReplanResult")

# the runtime's input names -> the sources the machine supervises
_SOURCE_OF = {"joint_states": "robot", "status": "robot", "camera_info": "camera", "hole": "hole",
              "object_pose": "tracker"}


class MasterLogic(Logic):
    """The shell around :class:`TaskMachine`: converts messages to the adapters and back, loads and saves skills."""

    def __init__(self, params: MasterParams):
        super().__init__(params)
        ik = kinematics_ik(_kinematics(self.cell)) if self.cell is not None else None
        skill = None
        if params.skill_file and os.path.exists(params.skill_file):
            skill = load(params.skill_file)  # a bad file: SkillError at start, naming the file and the key
        self.m = TaskMachine(params, ik=ik, skill=skill)

    def _publish(self, items: list) -> list:
        out = []
        for name, msg in items:
            if name == "skill":
                out += self._save(msg)
            elif name in ("plan_request", "replan_request"):
                cls = _PlanRequest if name == "plan_request" else _ReplanRequest
                if cls is None:
                    out += self._publish(self.m.on_adapter_missing(
                        f"{name}: no {'pbd.PlanRequest' if name == 'plan_request' else 'pbd.ReplanRequest'} "
                        f"message type in this build (planning branch not merged)"))
                else:
                    out.append((name, to_message(msg, cls)))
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

    def on_hole(self, msg: HoleEstimate):
        return self._publish(self.m.on_hole(msg))

    def on_object_pose(self, msg: ObjectPose):
        return self._publish(self.m.on_object_pose(msg))

    def on_demonstration(self, msg):
        if isinstance(msg, RawSample):
            log.error("demonstration of type %s refused: no pbd.Demonstration message type in this build", msg.type)
            return None
        return self._publish(self.m.on_demonstration(DemoView.from_message(msg)))

    def on_plan_result(self, msg):
        if isinstance(msg, RawSample):
            log.error("plan result of type %s refused: no pbd.PlanResult message type in this build", msg.type)
            return None
        return self._publish(self.m.on_plan_result(from_message(msg, PlanResult)))

    def on_replan_result(self, msg):
        if isinstance(msg, RawSample):
            log.error("replan result of type %s refused: no pbd.ReplanResult message type in this build", msg.type)
            return None
        return self._publish(self.m.on_replan_result(from_message(msg, ReplanResult)))

    def on_stale(self, input: str):
        src = _SOURCE_OF.get(input)
        return self._publish(self.m.on_stale(src)) if src else None


def _kinematics(cell):
    from sim.kinematics import Kinematics

    return Kinematics(cell)


NODE = NodeSpec(
    name="master", logic=MasterLogic, params=MasterParams, needs_cell=True,
    inputs={
        "command": Input(TaskCommand, source="operator/command", policy="all", required=False,
                         doc="teach / optimise / execute / run / abort / status / reset"),
        "joint_states": Input(JointState, source="sim_robot/joint_states", policy="latest", timeout_s=1.0,
                              doc="the master's clock (sim time) and the robot's liveliness"),
        "ee_pose": Input(PoseStamped, source="sim_robot/ee_pose", policy="latest", queue=8,
                         doc="TCP in base, to put the in-hand pose in base"),
        "gripper_state": Input(GripperState, source="sim_robot/gripper_state", policy="latest"),
        "status": Input(RobotStatus, source="sim_robot/status", policy="all", timeout_s=1.0,
                        doc="command acks and refusals; stops the master did not ask for (unexpected contact)"),
        "camera_info": Input(CameraInfo, source="depth_camera/camera_info", policy="latest", timeout_s=2.0,
                             required=False, doc="camera heartbeat (needed only while the camera is on)"),
        "hole": Input(HoleEstimate, source="hole_estimator/hole", policy="latest", timeout_s=2.0, required=False,
                      doc="hole estimate in base (Algorithm 1)"),
        "object_pose": Input(ObjectPose, source="tracker/object_pose", policy="latest", timeout_s=1.0,
                             required=False, doc="in-hand pose of the sample (gripper frame)"),
        "demonstration": Input(_Demonstration, source="demonstration/demonstration", policy="all", required=False,
                               doc="pbd.Demonstration (demonstration branch)"),
        "plan_result": Input(_PlanResult, source="global_planner/result", policy="all", required=False,
                             doc="pbd.PlanResult (planning branch), same request id"),
        "replan_result": Input(_ReplanResult, source="local_replanner/result", policy="all", required=False,
                               doc="pbd.ReplanResult (planning branch), same request id"),
    },
    outputs={
        "task_state": Output(TaskState, doc="on every transition, with the reason"),
        "stop": Output(Stop, doc="to sim_robot/stop: hold in place, with the reason"),
        "trajectory": Output(JointTrajectory, doc="to sim_robot/trajectory"),
        "gripper": Output(GripperCommand, doc="to sim_robot/gripper"),
        "cycle": Output(Scalar, doc="to sim_robot/cycle: the disk stops at a new angle (unit 'random')"),
        "enable": Output(Enable, doc="switches the camera, perception and demonstration nodes per phase"),
        **({"plan_request": Output(_PlanRequest, doc="to the global planner")} if _PlanRequest else {}),
        **({"replan_request": Output(_ReplanRequest, doc="to the local replanner")} if _ReplanRequest else {}),
    },
)

__all__ = ["NODE", "MasterLogic", "MasterParams", "TaskMachine", "Skill", "SkillError", "load", "save",
           "kinematics_ik"]
