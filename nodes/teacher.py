"""teacher: a synthetic operator teaching the peg-in-hole task on the robot itself (kinesthetic or pendant).

A subject of `nodes.demonstration.operator.SUBJECTS` teaches tray sample ``sample`` into the hole an operator
reaches first (`operator.TaskGeometry.from_cell`), starting ``start_s`` of sim time after the first
``joint_states`` sample it receives. It reads the robot's ``joint_states`` (joints, joint velocities and the sim
clock: the TCP pose and twist come from the arm's kinematics, as the sim's own ``ee_pose``) and publishes the
sim_robot commands a person at the cell would cause:

* ``method: kinesthetic``: the robot in free-drive pushed by the operator's hand, ``freedrive`` (pbd.FreeDrive,
  enabled, the spring-damper wrench at the TCP in base axes towards the intended path, at ``control_hz`` of sim
  time), and ``gripper`` (pbd.GripperCommand close / open) when the operator presses the external trigger. At the
  end of the demonstration free-drive is switched off (the robot holds).
* ``method: pendant``: ``jog`` (pbd.Jog, one Cartesian base axis at a time, the pendant's speeds 0.25 / 0.05 /
  0.01 m/s and incremental steps 5 / 1 / 0.2 mm near the goal, 0.5 / 0.05 rad/s about z) whenever the operator
  has looked at the tool again, and ``gripper`` close / open from the pendant's buttons.

With an ``enable`` input (pbd.Enable from ``master/enable`` for this instance name, `nodes.switch`) the master says
when to teach: switching on starts the operator ``start_s`` after the next ``joint_states`` (``Enable.mode``
names the method, "" = the ``method`` parameter), switching off ends the session (kinesthetic: free-drive off, the
robot holds). ``start_enabled`` (the teaching-only pipelines) starts at the first ``joint_states`` as before.

Logic: `nodes.demonstration.teaching.KinestheticSession` / `pendant_decide` over `operator.PendantOperator`, the
same code `teaching.run_demonstration` runs offline. The ``demo_recorder`` node makes the Demonstration record.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from pbd.contract import Input, Logic, NodeSpec, Output, RateGate, header, param
from schemas import Enable, FreeDrive, GripperCommand, Jog, JointState

from nodes.demonstration.operator import SUBJECTS
from nodes.switch import Switch

log = logging.getLogger("teacher")
_SUBJECT_NAMES = tuple(s.name for s in SUBJECTS)
_METHODS = ("kinesthetic", "pendant")


@dataclasses.dataclass(frozen=True)
class TeacherParams:
    method: str = param("kinesthetic", doc="how the operator teaches (an Enable's mode overrides it)",
                        choices=_METHODS)
    subject: str = param("s1_steady", doc="the synthetic operator (nodes.demonstration.operator.SUBJECTS)",
                         choices=_SUBJECT_NAMES)
    seed: int = param(0, unit="1", doc="seed of the operator's motion and decisions", ge=0)
    sample: int = param(4, unit="1", doc="tray sample the operator moves", ge=0)
    start_s: float = param(0.2, unit="s", doc="sim time from the first joint_states to the operator's start", ge=0)
    stiffness: float = param(800.0, unit="N/m", doc="kinesthetic: the hand's translational stiffness", gt=0)
    damping: float = param(60.0, unit="N s/m", doc="kinesthetic: damping on the velocity error", ge=0)
    rot_stiffness: float = param(15.0, unit="N m/rad", doc="kinesthetic: the hand's rotational stiffness", gt=0)
    rot_damping: float = param(0.8, unit="N m s/rad", doc="kinesthetic: damping on the angular velocity", ge=0)
    max_force: float = param(120.0, unit="N", doc="kinesthetic: the most force a hand exerts", gt=0)
    max_torque: float = param(15.0, unit="N m", doc="kinesthetic: the most torque a hand exerts", gt=0)
    control_hz: float = param(250.0, unit="Hz", doc="kinesthetic: update rate of the hand's wrench (sim time; "
                                                    "at most the joint_states rate)", gt=0)
    grip_force: float = param(25.0, unit="N", doc="force limit of the gripper commands", gt=0)
    start_enabled: bool = param(False, doc="teach from the first joint_states, before any pbd.Enable for this node "
                                           "(the teaching-only pipelines); False: wait for the master's enable")


class TeacherLogic(Logic):
    def __init__(self, params: TeacherParams):
        super().__init__(params)
        from nodes.demonstration.operator import TaskGeometry
        from sim.kinematics import Kinematics

        p = params
        if p.sample >= len(self.cell.sample_body_names):
            raise ValueError(f"sample {p.sample}: the cell has {len(self.cell.sample_body_names)} samples")
        self.kin = Kinematics(self.cell)
        self.task = TaskGeometry.from_cell(self.cell, sample=p.sample)
        self._names = list(self.cell.arm_joint_names)
        self._start_ns = int(round(p.start_s * 1e9))
        self.switch = Switch(self.node_name, p.start_enabled)
        self._session(p.method)

    def _session(self, method: str) -> None:
        """A fresh operator teaching by ``method`` (starts at the next joint_states)."""
        from nodes.demonstration.operator import OperatorModel
        from nodes.demonstration.teaching import KinestheticParams, KinestheticSession

        p = self.params
        self.method = method
        op = OperatorModel(SUBJECTS[_SUBJECT_NAMES.index(p.subject)], method, seed=p.seed)
        if method == "kinesthetic":
            kp = KinestheticParams(stiffness=p.stiffness, damping=p.damping, rot_stiffness=p.rot_stiffness,
                                   rot_damping=p.rot_damping, max_force=p.max_force, max_torque=p.max_torque,
                                   control_rate=p.control_hz)
            self.session = KinestheticSession(op.intended_path(self.task), kp)
            self.gate = RateGate(p.control_hz)
        else:
            self.pendant = op.pendant(self.task)
        self.t0_ns: int | None = None  # the operator's start (sim time)
        self.done = False  # the demonstration is over: nothing more is published

    def on_enable(self, msg: Enable):
        was = self.switch.on
        if not self.switch.update(msg):
            return None
        if self.switch.on:
            mode = msg.mode or self.params.method
            if mode not in _METHODS:
                log.warning("enable: mode %r is not a method of this teacher (%s); teaching by %s", mode,
                            ", ".join(_METHODS), self.params.method)
                mode = self.params.method
            if mode != self.method or self.t0_ns is not None:  # the one built at start is still fresh otherwise
                self._session(mode)
            log.info("teaching by %s (%s)", mode, msg.reason)
            return None
        if was and self.method == "kinesthetic" and not self.done:  # the robot holds where the hand left it
            self.done = True
            return [("freedrive", FreeDrive(header=header(msg.header.stamp_ns, "base"), enabled=False,
                                            wrench=np.zeros(6)))]
        self.done = True
        return None

    def _gripper(self, ns: int, action: str) -> tuple:
        return ("gripper", GripperCommand(header=header(ns), action=action, force=self.params.grip_force))

    def on_joint_states(self, msg: JointState):
        if not self.switch.on:
            return None
        ns = int(msg.header.stamp_ns)
        if self.t0_ns is None:
            self.t0_ns = ns + self._start_ns
        if self.done or ns < self.t0_ns:
            return None
        names = list(msg.name)
        if sorted(names) != sorted(self._names):
            raise ValueError(f"joint_states names {names} are not the arm's {self._names}")
        idx = [names.index(n) for n in self._names]
        q = np.asarray(msg.position, float)[idx]
        t = (ns - self.t0_ns) * 1e-9
        if self.method == "kinesthetic":
            return self._kinesthetic(ns, t, q, np.asarray(msg.velocity, float)[idx])
        return self._pendant(ns, t, q)

    def _kinesthetic(self, ns: int, t: float, q, qd):
        from nodes.demonstration.teaching import tcp_twist

        ses = self.session
        if t >= ses.end_s:
            self.done = True
            return [("freedrive", FreeDrive(header=header(ns, "base"), enabled=False, wrench=np.zeros(6)))]
        out = [self._gripper(ns, a) for a in ses.due_events(t)]
        if self.gate.due(ns):
            v, w = tcp_twist(self.kin, q, qd)
            wrench = ses.wrench(t, self.kin.T_base_tcp(q), v, w)
            out.append(("freedrive", FreeDrive(header=header(ns, "base"), enabled=True, wrench=wrench)))
        return out

    def _pendant(self, ns: int, t: float, q):
        from nodes.demonstration.teaching import pendant_decide

        po = self.pendant
        if t < po.t_next:
            return None
        cmd = pendant_decide(po, t, self.kin.T_base_tcp(q))
        if cmd is None:
            return None
        if cmd[0] == "jog":
            twist = np.zeros(6)
            twist[cmd[1]] = cmd[2]
            return [("jog", Jog(header=header(ns, "base"), frame="base", twist=twist, duration_s=cmd[3]))]
        if cmd[0] == "gripper":
            return [self._gripper(ns, cmd[1])]
        self.done = True  # ("done",)
        return None


NODE = NodeSpec(
    name="teacher", logic=TeacherLogic, params=TeacherParams, needs_cell=True,
    inputs={"joint_states": Input(JointState, source="sim_robot/joint_states", policy="latest", queue=1,
                                  doc="the robot's joints and joint velocities, and the sim clock"),
            "enable": Input(Enable, policy="all", required=False,
                            doc="wire to master/enable: teach now (mode: the method) / stop (nodes.switch)")},
    outputs={"freedrive": Output(FreeDrive, doc="kinesthetic: free-drive on, the hand's wrench at the TCP (base)"),
             "jog": Output(Jog, doc="pendant: a Cartesian jog along one base axis"),
             "gripper": Output(GripperCommand, doc="the external trigger / the pendant's gripper buttons")},
)
