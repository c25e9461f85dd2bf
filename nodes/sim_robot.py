"""sim_robot: the simulated cell (UR5 + adaptive gripper + D435 mount + polishing machine) in MuJoCo.

The sim advances ``rtf / tick_hz`` seconds of sim time per tick (real time by default). With ``rtf: 0`` it
advances ``afap_step_s`` per tick; set ``tick_hz: -1`` too to tick as fast as possible (with the pipeline's
``paced:`` nodes, as fast as they allow: rtf is then an upper bound, see pbd/pacing.py). Commands are never
dropped; a refused command (NaN, outside joint limits, over velocity/acceleration limits, bad timing, more than
``sim.robot.MAX_TRAJECTORY_POINTS`` knots, a disk angle beyond ``sim.robot.MAX_DISK_ANGLE``) leaves the robot as
it was, is logged and is reported in ``status``. If MuJoCo ever finds the state unstable (and resets it), the
node exits with the reason instead of going on from the reset (the pipeline's restart policy applies). The robot
stops on unexpected contact above the cell's force limit. Frames: ``base`` = MuJoCo world = UR5 base_link;
quaternions (w, x, y, z). The scene state (true poses of every body, for renderers) is privileged and the
``truth/**`` streams are ground truth: the spec says so, and ``pbd check`` keeps them from perception, planning
and the master. ``pbd describe sim_robot`` lists the streams and parameters.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from pbd.contract import FatalError, Input, Logic, NodeSpec, Output, RateGate, header, param, to_ns
from schemas import (Contacts, FreeDrive, GripperCommand, GripperState, Header, Jog, JointServo, JointState,
                     JointTrajectory, Pose, PoseArray, PoseStamped, RobotStatus, Scalar, SceneState, Stop)
from sim.robot import MAX_TRAJECTORY_POINTS, CommandRejected, SimRobot, SimUnstable

log = logging.getLogger("sim_robot")


@dataclasses.dataclass(frozen=True)
class SimRobotParams:
    tick_hz: float = param(125.0, unit="Hz", doc="publication rate of joint_states and friends; -1: as fast as "
                                                 "possible")
    rtf: float = param(1.0, unit="1", doc="real-time factor (sim s per wall s); 0: afap_step_s per tick", ge=0)
    afap_step_s: float = param(0.008, unit="s", doc="sim time per tick when rtf is 0", gt=0)
    seed: int = param(0, unit="1", doc="seed of the next cycles' disk angles", ge=0)
    state_hz: float = param(60.0, unit="Hz", doc="rate of the scene state for renderers (sim time)", gt=0)
    reload_tray: bool = param(False, doc="at each cycle command, every sample not held goes back to its place on the "
                                         "tray (the operator reloads it: a skill then grasps the same place every "
                                         "cycle)")
    truth_hz: float = param(10.0, unit="Hz", doc="rate of the ground-truth streams (sim time); 0: off", ge=0)
    sleep: bool = param(False, doc="MuJoCo's sleeping islands (sim.robot.SimRobot sleep): bodies at rest (the tray's "
                                   "other samples, the disk) are not integrated until touched; about half the "
                                   "sim's CPU per tick, outcomes differ by micrometres (the teaching sim sleeps)")

    def __post_init__(self):
        if self.tick_hz == 0 or (self.tick_hz < 0 and self.tick_hz != -1):
            raise ValueError(f"tick_hz must be > 0, or -1 (as fast as possible), got {self.tick_hz}")


class SimRobotLogic(Logic):
    def __init__(self, params: SimRobotParams):
        super().__init__(params)
        self.robot = SimRobot(self.cell, seed=params.seed, sleep=params.sleep)
        self.dt = self.robot.dt
        self.sim_per_tick = params.rtf / params.tick_hz if params.rtf > 0 and params.tick_hz > 0 else params.afap_step_s
        self._carry = 0.0
        self._state_gate = RateGate(params.state_hz)
        self._truth_gate = RateGate(params.truth_hz) if params.truth_hz > 0 else None
        self._next_status = 0.0
        self._status_key = None
        self.accepted = 0
        self.rejected = 0
        self.last = ("", True, "")

    # ------------------------------------------------------------ commands
    def _command(self, input: str, do) -> list:
        """Run command ``do() -> description``; a refusal leaves the robot as it was. Either way: the status."""
        try:
            what = do()
        except CommandRejected as e:
            self.rejected += 1
            self.last = (input, False, e.reason)
            log.warning("refused %s: %s", input, e.reason)
            return [self._status()]
        self.accepted += 1
        self.last = (input, True, what)
        return [self._status()]

    def on_trajectory(self, msg: JointTrajectory):
        def do():
            if len(msg.times) > MAX_TRAJECTORY_POINTS:  # before any work on it: the handler stays short
                raise CommandRejected(f"trajectory: {len(msg.times)} points, more than the "
                                      f"{MAX_TRAJECTORY_POINTS} one command may hold (send it in pieces)")
            pos, vel = self._reorder(msg.joint_names, msg.positions, msg.velocities)
            start = msg.start_ns * 1e-9 if msg.start_ns > 0 else None
            self.robot.set_trajectory(np.asarray(msg.times), pos, vel, start_time=start)
            return f"trajectory of {len(msg.times)} points over {msg.times[-1] if len(msg.times) else 0:.3f} s"
        return self._command("trajectory", do)

    def on_servo(self, msg: JointServo):
        def do():
            pos, _ = self._reorder(msg.joint_names, msg.position[None, :], None)
            self.robot.servo(pos[0])
            return "servo"
        return self._command("servo", do)

    def on_jog(self, msg: Jog):
        def do():
            self.robot.jog(np.asarray(msg.twist), frame=msg.frame, dt=msg.duration_s)
            return f"jog ({msg.frame})"
        return self._command("jog", do)

    def on_freedrive(self, msg: FreeDrive):
        def do():
            r = self.robot
            frame = msg.header.frame_id or "base"
            if frame not in ("base", "tool"):
                raise CommandRejected(f"freedrive: wrench frame must be 'base' or 'tool', got {frame!r}")
            if msg.enabled:
                r.apply_wrench(np.asarray(msg.wrench), frame=frame)
                r.freedrive(True)
            else:
                r.apply_wrench(np.zeros(6))
                r.freedrive(False)
            return f"freedrive {'on' if msg.enabled else 'off'}"
        return self._command("freedrive", do)

    def on_gripper(self, msg: GripperCommand):
        def do():
            self.robot.gripper(msg.position if msg.action == "position" else msg.action, force=msg.force)
            return f"gripper {msg.action}"
        return self._command("gripper", do)

    def on_stop(self, msg: Stop):
        def do():
            self.robot.stop(msg.reason or "stop requested")
            return "stop"
        return self._command("stop", do)

    def on_cycle(self, msg: Scalar):
        def do():
            angle = self.robot.next_cycle(None if msg.unit == "random" else msg.value,
                                          reload_tray=self.params.reload_tray)
            return f"cycle: disk stops at {angle:.4f} rad"
        return self._command("cycle", do)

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
        r = self.robot
        t = r.time
        ns = to_ns(t)
        ee = r.ee_pose()
        out = [
            ("joint_states", r.joint_state()),
            ("ee_pose", PoseStamped(header=Header(stamp_ns=ns, frame_id="base"), child_frame_id="tcp", pose=ee.tcp)),
            ("flange_pose", PoseStamped(header=Header(stamp_ns=ns, frame_id="base"), child_frame_id="flange",
                                        pose=ee.flange)),
            ("gripper_state", r.gripper_state()),
            ("clock", Scalar(header=Header(stamp_ns=ns), value=t, unit="s")),
        ]
        if self._state_gate.due(ns):
            out.append(("state", r.state()))
        if self._truth_gate is not None and self._truth_gate.due(ns):
            out += self._truth(ns)
        key = (r.mode, r.reason)  # = (status().mode, status().reason), without building the message every tick
        if key != self._status_key or t >= self._next_status:
            self._status_key = key
            self._next_status = t + 0.1
            out.append(self._status())
        return out

    def _truth(self, ns: int):
        tr = self.robot.truth()
        c = tr.contacts
        return [
            ("truth/samples", PoseArray(header=header(ns, "base"), names=list(tr.sample_names),
                                        positions=tr.sample_poses[:, :3], orientations=tr.sample_poses[:, 3:])),
            ("truth/holes", PoseArray(header=header(ns, "base"), names=list(tr.hole_names),
                                      positions=tr.hole_poses[:, :3], orientations=tr.hole_poses[:, 3:])),
            ("truth/disk_angle", Scalar(header=header(ns, "base"), value=tr.disk_angle, unit="rad")),
            ("truth/contacts", Contacts(header=header(ns, "base"), pairs=[f"{x.body1}|{x.body2}" for x in c],
                                        forces=np.array([x.normal_force for x in c], float),
                                        positions=np.array([x.position for x in c], float).reshape(-1, 3))),
        ]

    def _status(self):
        inp, ok, detail = self.last
        return ("status", dataclasses.replace(self.robot.status(), last_command=inp, accepted=ok, detail=detail,
                                              commands_accepted=self.accepted, commands_rejected=self.rejected))


_TRUTH = dict(truth=True, doc="ground truth, for evaluation and recording only")

def _tick_rate(p: SimRobotParams) -> float:
    """Ticks per second of sim time: tick_hz / rtf, or 1 / afap_step_s with rtf 0."""
    return p.tick_hz / p.rtf if p.rtf > 0 and p.tick_hz > 0 else 1.0 / p.afap_step_s


NODE = NodeSpec(
    name="sim_robot", logic=SimRobotLogic, params=SimRobotParams, needs_cell=True, tick_catch_up_s=0.25,
    inputs={
        "trajectory": Input(JointTrajectory, policy="all", required=False,
                            doc="time-parameterized joint path; start_ns inside the running one replaces its tail"),
        "servo": Input(JointServo, policy="latest", queue=1, required=False,
                       doc="streamed joint target (teleoperation), rate limited"),
        "jog": Input(Jog, policy="all", required=False, doc="Cartesian jog step (pendant)"),
        "freedrive": Input(FreeDrive, policy="latest", queue=1, required=False,
                           doc="gravity-compensated free drive moved by an external wrench (kinesthetic teaching)"),
        "gripper": Input(GripperCommand, policy="all", required=False, doc="open / close / position"),
        "stop": Input(Stop, policy="all", required=False, doc="hold in place"),
        "cycle": Input(Scalar, policy="all", required=False,
                       doc="new polishing cycle: the disk stops at value rad (unit 'rad') or a seeded random angle "
                           "(unit 'random')"),
    },
    outputs={
        "joint_states": Output(JointState, doc="every tick", rate=_tick_rate),
        "ee_pose": Output(PoseStamped, doc="TCP in base", rate=_tick_rate),
        "flange_pose": Output(PoseStamped, doc="flange in base", rate=_tick_rate),
        "gripper_state": Output(GripperState, rate=_tick_rate),
        "clock": Output(Scalar, doc="sim time, s", rate=_tick_rate),
        "state": Output(SceneState, privileged=True, doc="qpos + movable body poses, for renderers (state_hz)",
                        rate="state_hz"),
        "status": Output(RobotStatus, doc="on change and at 10 Hz"),
        "truth/samples": Output(PoseArray, rate="truth_hz", **_TRUTH),
        "truth/holes": Output(PoseArray, rate="truth_hz", **_TRUTH),
        "truth/disk_angle": Output(Scalar, rate="truth_hz", **_TRUTH),
        "truth/contacts": Output(Contacts, rate="truth_hz", **_TRUTH),
    },
)
