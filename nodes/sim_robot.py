"""sim_robot: the simulated cell (UR5 + adaptive gripper + D435 mount + polishing machine) in MuJoCo.

Consumes (commands; never-drop):
  ``trajectory`` pbd.JointTrajectory  time-parameterized joint path; ``start_ns`` inside the running one replaces its tail
  ``servo``      pbd.JointServo       streamed joint targets (teleoperation), rate limited
  ``jog``        pbd.Jog              Cartesian jog step (pendant)
  ``freedrive``  pbd.FreeDrive        gravity-compensated free drive moved by an external wrench (kinesthetic teaching)
  ``gripper``    pbd.GripperCommand   open / close / position
  ``stop``       pbd.Stop             hold in place
  ``cycle``      pbd.Scalar           start a new polishing cycle: the disk stops at ``value`` rad (unit "rad",
                                      |value| <= sim.robot.MAX_DISK_ANGLE), or at a seeded random angle (unit "random")
Produces (frames: ``base`` = MuJoCo world = UR5 base_link; quaternions w, x, y, z):
  ``joint_states`` pbd.JointState (every tick, 125 Hz by default), ``ee_pose`` pbd.PoseStamped (TCP in base),
  ``flange_pose`` pbd.PoseStamped, ``gripper_state`` pbd.GripperState, ``clock`` pbd.Scalar (sim time, s),
  ``state`` pbd.SceneState (qpos + movable body poses, for renderers), ``status`` pbd.RobotStatus (on change
  and at 10 Hz), and ground truth for evaluation and recording only: ``truth/samples``, ``truth/holes``
  (pbd.PoseArray), ``truth/disk_angle`` (pbd.Scalar, rad), ``truth/contacts`` (pbd.Contacts).

The sim advances ``rtf / tick_hz`` seconds of sim time per tick (real time by default). With ``rtf: 0`` it
advances ``afap_step_s`` per tick; set ``tick_hz: -1`` too to tick as fast as possible. A refused command
(NaN, outside joint limits, over velocity/acceleration limits, bad timing, more than
``sim.robot.MAX_TRAJECTORY_POINTS`` knots, a disk angle beyond ``MAX_DISK_ANGLE``) leaves the robot as it was, is
logged and is reported in ``status``. If MuJoCo ever finds the state unstable (and resets it), the node exits
with the reason instead of going on from the reset (the pipeline's restart policy applies). The robot stops on unexpected contact above the cell's force limit.
"""

from __future__ import annotations

import logging

import numpy as np

from pbd.node import FatalError, Input, Logic, NodeSpec, Output, Param
from schemas import (Contacts, FreeDrive, GripperCommand, GripperState, Header, Jog, JointServo, JointState,
                     JointTrajectory, Pose, PoseArray, PoseStamped, RobotStatus, Scalar, SceneState, Stop)
from sim.cell import CellParams, build_cell
from sim.robot import MAX_TRAJECTORY_POINTS, CommandRejected, SimRobot, SimUnstable

log = logging.getLogger("sim_robot")


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _pose(p) -> Pose:
    return Pose(position=np.asarray(p.position, float), orientation=np.asarray(p.quaternion_wxyz, float))


class SimRobotLogic(Logic):
    def __init__(self, params):
        super().__init__(params)
        self.cell = build_cell(CellParams(), seed=params.cell_seed)
        self.robot = SimRobot(self.cell, seed=params.seed)
        self.dt = self.robot.dt
        self.sim_per_tick = params.rtf / params.tick_hz if params.rtf > 0 and params.tick_hz > 0 else params.afap_step_s
        self._carry = 0.0
        self._next_state = 0.0
        self._next_truth = 0.0
        self._next_status = 0.0
        self._status_key = None
        self.accepted = 0
        self.rejected = 0
        self.last = ("", True, "")

    # ------------------------------------------------------------ commands
    def on_message(self, input, msg):
        r = self.robot
        try:
            if input == "trajectory":
                if len(msg.times) > MAX_TRAJECTORY_POINTS:  # before any work on it: the handler stays short
                    raise CommandRejected(f"trajectory: {len(msg.times)} points, more than the "
                                          f"{MAX_TRAJECTORY_POINTS} one command may hold (send it in pieces)")
                pos, vel = self._reorder(msg.joint_names, msg.positions, msg.velocities)
                start = msg.start_ns * 1e-9 if msg.start_ns > 0 else None
                r.set_trajectory(np.asarray(msg.times), pos, vel, start_time=start)
                what = f"trajectory of {len(msg.times)} points over {msg.times[-1] if len(msg.times) else 0:.3f} s"
            elif input == "servo":
                pos, _ = self._reorder(msg.joint_names, msg.position[None, :], None)
                r.servo(pos[0])
                what = "servo"
            elif input == "jog":
                r.jog(np.asarray(msg.twist), frame=msg.frame, dt=msg.duration_s)
                what = f"jog ({msg.frame})"
            elif input == "freedrive":
                frame = msg.header.frame_id or "base"
                if frame not in ("base", "tool"):
                    raise CommandRejected(f"freedrive: wrench frame must be 'base' or 'tool', got {frame!r}")
                if msg.enabled:
                    r.apply_wrench(np.asarray(msg.wrench), frame=frame)
                    r.freedrive(True)
                else:
                    r.apply_wrench(np.zeros(6))
                    r.freedrive(False)
                what = f"freedrive {'on' if msg.enabled else 'off'}"
            elif input == "gripper":
                cmd = msg.position if msg.action == "position" else msg.action
                r.gripper(cmd, force=msg.force)
                what = f"gripper {msg.action}"
            elif input == "stop":
                r.stop(msg.reason or "stop requested")
                what = "stop"
            elif input == "cycle":
                angle = r.next_cycle(None if msg.unit == "random" else msg.value)
                what = f"cycle: disk stops at {angle:.4f} rad"
            else:
                return None
        except CommandRejected as e:
            self.rejected += 1
            self.last = (input, False, e.reason)
            log.warning("refused %s: %s", input, e.reason)
            return [self._status()]
        self.accepted += 1
        self.last = (input, True, what)
        return [self._status()]

    def _reorder(self, names, positions, velocities):
        want = list(self.cell.arm_joint_names)
        names = list(names)
        if sorted(names) != sorted(want):
            raise CommandRejected(f"joint_names {names} must be the arm's joints {want}")
        idx = [names.index(n) for n in want]
        pos = np.asarray(positions)[:, idx]
        vel = None if velocities is None else np.asarray(velocities)[:, idx]
        return pos, vel

    # ------------------------------------------------------------ stepping and outputs
    def on_tick(self):
        want = self.sim_per_tick / self.dt + self._carry
        n = int(want)
        self._carry = want - n
        if n:
            try:
                self.robot.step(n)
            except SimUnstable as e:  # never go on from a state MuJoCo reset behind everyone's back
                raise FatalError(str(e)) from e
        return self.outputs()

    def outputs(self) -> list:
        r, p = self.robot, self.params
        t = r.time
        h = lambda frame="base": Header(stamp_ns=_ns(t), frame_id=frame)  # noqa: E731
        js = r.joint_state()
        ee = r.ee_pose()
        gs = r.gripper_state()
        out = [
            ("joint_states", JointState(header=h(), name=list(js.name), position=js.position, velocity=js.velocity,
                                        effort=js.effort)),
            ("ee_pose", PoseStamped(header=h(), child_frame_id="tcp", pose=_pose(ee.tcp))),
            ("flange_pose", PoseStamped(header=h(), child_frame_id="flange", pose=_pose(ee.flange))),
            ("gripper_state", GripperState(header=h(), opening=gs.opening, force=gs.force, grasped=gs.grasped,
                                           object=gs.object_name)),
            ("clock", Scalar(header=h(""), value=t, unit="s")),
        ]
        if t + 1e-12 >= self._next_state:
            self._next_state = max(self._next_state + 1.0 / p.state_hz, t)
            st = r.state()
            out.append(("state", SceneState(header=h("base"), cell=self.cell.id, qpos=st.qpos,
                                            body_names=list(st.body_names), positions=st.body_poses[:, :3],
                                            orientations=st.body_poses[:, 3:])))
        if p.truth_hz > 0 and t + 1e-12 >= self._next_truth:
            self._next_truth = max(self._next_truth + 1.0 / p.truth_hz, t)
            out += self._truth(h)
        status = r.status()
        key = (status.mode, status.reason)
        if key != self._status_key or t >= self._next_status:
            self._status_key = key
            self._next_status = t + 0.1
            out.append(self._status())
        return out

    def _truth(self, h):
        tr = self.robot.truth()
        c = tr.contacts
        return [
            ("truth/samples", PoseArray(header=h(), names=list(tr.sample_names), positions=tr.sample_poses[:, :3],
                                        orientations=tr.sample_poses[:, 3:])),
            ("truth/holes", PoseArray(header=h(), names=list(tr.hole_names), positions=tr.hole_poses[:, :3],
                                      orientations=tr.hole_poses[:, 3:])),
            ("truth/disk_angle", Scalar(header=h(), value=tr.disk_angle, unit="rad")),
            ("truth/contacts", Contacts(header=h(), pairs=[f"{x.body1}|{x.body2}" for x in c],
                                        forces=np.array([x.normal_force for x in c], float),
                                        positions=np.array([x.position for x in c], float).reshape(-1, 3))),
        ]

    def _status(self):
        s = self.robot.status()
        inp, ok, detail = self.last
        return ("status", RobotStatus(header=Header(stamp_ns=_ns(s.time), frame_id=""), mode=s.mode,
                                      stopped=s.stopped, reason=s.reason, last_command=inp, accepted=ok, detail=detail,
                                      commands_accepted=self.accepted, commands_rejected=self.rejected))


NODE = NodeSpec(
    name="sim_robot", logic=SimRobotLogic, tick_catch_up_s=0.25,
    inputs={
        "trajectory": Input(JointTrajectory, policy="all", required=False, doc="joint trajectory (preempts the tail)"),
        "servo": Input(JointServo, policy="latest", queue=1, required=False, doc="streamed joint target"),
        "jog": Input(Jog, policy="all", required=False, doc="Cartesian jog step"),
        "freedrive": Input(FreeDrive, policy="latest", queue=1, required=False, doc="free drive + external wrench"),
        "gripper": Input(GripperCommand, policy="all", required=False),
        "stop": Input(Stop, policy="all", required=False),
        "cycle": Input(Scalar, policy="all", required=False, doc="new polishing cycle (disk angle)"),
    },
    outputs={
        "joint_states": Output(JointState), "ee_pose": Output(PoseStamped), "flange_pose": Output(PoseStamped),
        "gripper_state": Output(GripperState), "clock": Output(Scalar), "state": Output(SceneState),
        "status": Output(RobotStatus),
        "truth/samples": Output(PoseArray), "truth/holes": Output(PoseArray), "truth/disk_angle": Output(Scalar),
        "truth/contacts": Output(Contacts),
    },
    params={
        "tick_hz": Param(125.0, "Hz", "publication rate of joint_states and friends; -1: as fast as possible"),
        "rtf": Param(1.0, "1", "real-time factor (sim s per wall s); 0: afap_step_s per tick"),
        "afap_step_s": Param(0.008, "s", "sim time per tick when rtf is 0"),
        "cell_seed": Param(0, "1", "seed of the cell description (disk angle, sample heights); renderers must match"),
        "seed": Param(0, "1", "seed of the next cycles' disk angles"),
        "state_hz": Param(60.0, "Hz", "rate of the scene state for renderers (sim time)"),
        "truth_hz": Param(10.0, "Hz", "rate of the ground-truth streams (sim time); 0: off"),
    },
)
