"""demo_recorder: the Demonstration record of a teaching run, whatever the method (kinesthetic, pendant, teleoperation).

Watches the robot's ``joint_states`` (sampled at ``record_hz`` of sim time; the TCP from the arm's kinematics) and
the operator's ``gripper`` commands (pbd.GripperCommand from the teacher or from fusion_ik: "close" / "open", or a
"position" below / above the middle of the gripper's range, a change of state making one gripper event), and
``end_after_s`` of sim time after the release (the first open after a close) publishes one ``demonstration``
(pbd.Demonstration: joint, TCP and object paths, gripper events, grasp / release / target poses, teaching time
from grasp to release as in Table I), stamped with the first sample's time. The object path is the TCP path
through the nominal grasp offset while the gripper is closed (no ground truth is read). The recorder writes it to
the MCAP like any stream. A run that ends before the release publishes nothing (logged at close).

With an ``enable`` input (pbd.Enable from ``master/enable``, for this instance name; `nodes.switch`) the master
says when a demonstration is taught: switching on starts a fresh record (``Enable.mode`` names the method, "" =
the ``method`` parameter), switching off drops an unfinished one. ``start_enabled`` records from the start.
Logic: `nodes.demonstration.teaching.DemonstrationRecorder`.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from pbd.contract import Input, Logic, NodeSpec, Output, RateGate, param
from schemas import Demonstration, Enable, GripperCommand, JointState

from nodes.demonstration.operator import METHODS
from nodes.switch import Switch

log = logging.getLogger("demo_recorder")


@dataclasses.dataclass(frozen=True)
class DemoRecorderParams:
    method: str = param("kinesthetic", doc="the teaching method the record names", choices=METHODS)
    subject: str = param("", doc="who teaches (the record's subject)")
    sample: int = param(4, unit="1", doc="tray sample being taught (the object and its target hole)", ge=0)
    record_hz: float = param(125.0, unit="Hz", doc="sampling rate of the paths (sim time)", gt=0)
    end_after_s: float = param(2.0, unit="s", doc="sim time after the release at which the record is published",
                               ge=0)
    start_enabled: bool = param(True, doc="record from the start, before any pbd.Enable for this node")
    follow: str = param("", doc="instance name whose pbd.Enable this recorder follows ('' = its own; e.g. "
                                "'teacher': it records what the master asks the teacher to teach)")


class DemoRecorderLogic(Logic):
    def __init__(self, params: DemoRecorderParams):
        super().__init__(params)
        from nodes.demonstration.operator import TaskGeometry
        from sim.kinematics import Kinematics

        p = params
        if p.sample >= len(self.cell.sample_body_names):
            raise ValueError(f"sample {p.sample}: the cell has {len(self.cell.sample_body_names)} samples")
        self.task = TaskGeometry.from_cell(self.cell, sample=p.sample)
        self.kin = Kinematics(self.cell)
        self._names = list(self.cell.arm_joint_names)
        lo, hi = self.cell.params.gripper.opening_range
        self._mid = 0.5 * (lo + hi)
        self.switch = Switch(p.follow or self.node_name, p.start_enabled)
        self._new_record(p.method)

    def _new_record(self, method: str) -> None:
        from nodes.demonstration.teaching import DemonstrationRecorder

        self.rec = DemonstrationRecorder.for_task(method, self.params.subject, self.cell, self.task)
        self.gate = RateGate(self.params.record_hz)
        self.closed = False
        self.first_ns: int | None = None
        self.published = False

    def on_enable(self, msg: Enable):
        was = self.switch.on
        if not self.switch.update(msg):
            return None
        if self.switch.on:
            mode = msg.mode or self.params.method
            if mode not in METHODS:
                log.warning("enable: mode %r is not a teaching method (%s); recording as %s", mode,
                            ", ".join(METHODS), self.params.method)
                mode = self.params.method
            self._new_record(mode)
        elif was and not self.published and self.rec.t:
            log.warning("switched off before the release: the unfinished demonstration is dropped (%s)", msg.reason)
        return None

    def on_joint_states(self, msg: JointState):
        if self.published or not self.switch.on:
            return None
        ns = int(msg.header.stamp_ns)
        names = list(msg.name)
        if sorted(names) != sorted(self._names):
            raise ValueError(f"joint_states names {names} are not the arm's {self._names}")
        t = ns * 1e-9
        tr = self.rec.release_time
        end = tr is not None and t >= tr + self.params.end_after_s
        if self.gate.due(ns) or end:
            q = np.asarray(msg.position, float)[[names.index(n) for n in self._names]]
            if self.first_ns is None:
                self.first_ns = ns
            self.rec.sample(t, q, self.kin.T_base_tcp(q))
        if not end:
            return None
        self.published = True
        return [("demonstration", self.rec.build(stamp_ns=self.first_ns))]

    def on_gripper(self, msg: GripperCommand):
        if self.published or not self.switch.on:
            return None
        if msg.action == "position":
            closed = msg.position < self._mid
        else:
            closed = msg.action == "close"
        if closed != self.closed:
            self.closed = closed
            lo, hi = self.cell.params.gripper.opening_range
            opening = msg.position if msg.action == "position" else (lo if closed else hi)
            self.rec.gripper(msg.header.stamp_ns * 1e-9, "close" if closed else "open", opening)
        return None

    def close(self):
        if not self.published and self.switch.on:
            log.warning("no Demonstration published: %s", "no release seen" if self.rec.t else "no joint_states")
        return None


NODE = NodeSpec(
    name="demo_recorder", logic=DemoRecorderLogic, params=DemoRecorderParams, needs_cell=True,
    inputs={"joint_states": Input(JointState, source="sim_robot/joint_states", policy="all",
                                  doc="the robot's joints and the sim clock"),
            "gripper": Input(GripperCommand, source="teacher/gripper", policy="all",
                             doc="the operator's gripper commands (teacher or fusion_ik)"),
            "enable": Input(Enable, policy="all", required=False,
                            doc="wire to master/enable: teach now (mode: the method) / stop (nodes.switch)")},
    outputs={"demonstration": Output(Demonstration, doc="one record when the demonstration ends")},
)
