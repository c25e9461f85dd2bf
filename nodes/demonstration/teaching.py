"""Teaching the task three ways on the simulated cell, and the `Demonstration` record they all end in.

* **Kinesthetic** (`KinestheticTeacher`): the robot is in free-drive (gravity compensated, position gains off) and
  the operator's hand pulls the flange along their intended path: a spring-damper wrench at the TCP,
  F = K (p_goal - p) + D (v_goal - v), tau = K_r log(R_goal R^T) + D_r (0 - w), clamped to what a hand exerts;
  the gripper follows an external trigger (the operator's button). The wrench goes to the sim through the
  `pbd.FreeDrive` command (`SimRobot.apply_wrench`, which exists: no change to the sim was needed).
* **Teleoperation**: the operator's hand (glove emulator) -> `FusionIK` -> `TeleopMapping` -> servo targets and
  gripper commands.
* **Pendant** (`PendantOperator` in `operator`): Cartesian jogs along one base axis at a time.

`DemonstrationRecorder` samples the robot at ``record_rate`` in sim time and builds one `pbd.Demonstration` (joint,
TCP and object paths, gripper events, grasp / release / target poses, teaching time from grasp to release as in
Table I). The object path is the TCP path carried through the nominal grasp offset while the gripper is closed
(no ground truth is read to make the record). `run_demonstration` runs a whole demonstration offline on
`sim.robot.SimRobot`; `replay` replays one directly (servo streaming at the recorded times) and checks with the
sim's ground truth whether the sample ended in the hole.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from schemas import Demonstration, GripperEvent, Header, Pose
from schemas.geometry import inv_T, log_SO3, make_T, rot_z

from .operator import R_DOWN, SUBJECTS, OperatorEyes, OperatorModel, Subject, TaskGeometry


@dataclass(frozen=True)
class KinestheticParams:
    """The operator's hand on the robot: stiffness [N/m], damping [N s/m] (on the velocity error),
    rot_stiffness [N m/rad], rot_damping [N m s/rad], max_force [N], max_torque [N m] (what a hand exerts),
    control_rate: how often the hand's wrench is updated [Hz]."""

    stiffness: float = 800.0
    damping: float = 60.0
    rot_stiffness: float = 15.0
    rot_damping: float = 0.8
    max_force: float = 120.0
    max_torque: float = 15.0
    control_rate: float = 250.0


class KinestheticTeacher:
    """The hand's spring-damper: `wrench(T_goal, v_goal, T_tcp, v_tcp, w_tcp)` -> (6,) (fx, fy, fz [N],
    tx, ty, tz [N m]) in base axes at the TCP, clamped in magnitude to ``max_force`` / ``max_torque``."""

    def __init__(self, params: KinestheticParams = KinestheticParams()):
        self.p = params

    def wrench(self, T_goal, v_goal, T_tcp, v_tcp, w_tcp) -> np.ndarray:
        p = self.p
        f = p.stiffness * (T_goal[:3, 3] - T_tcp[:3, 3]) + p.damping * (np.asarray(v_goal) - v_tcp)
        tau = p.rot_stiffness * log_SO3(T_goal[:3, :3] @ T_tcp[:3, :3].T) - p.rot_damping * np.asarray(w_tcp)
        nf, nt = np.linalg.norm(f), np.linalg.norm(tau)
        if nf > p.max_force:
            f = f * (p.max_force / nf)
        if nt > p.max_torque:
            tau = tau * (p.max_torque / nt)
        return np.concatenate([f, tau])


class KinestheticSession:
    """The kinesthetic operator over a demonstration, shared by `run_demonstration` and the ``teacher`` node: the
    intended path ``ip`` (`operator.IntendedPath`, time [s] from the operator's start) and the hand
    (`KinestheticTeacher`). `due_events(t)` pops the gripper trigger presses due by ``t`` [s] ("close" / "open"),
    `wrench(t, T_tcp, v, w)` is the hand's wrench (base axes, at the TCP) towards the intended pose at ``t``;
    the demonstration is over at ``end_s`` [s] (1 s after the path's end)."""

    def __init__(self, ip, params: KinestheticParams = KinestheticParams()):
        self.ip, self.params = ip, params
        self.hand = KinestheticTeacher(params)
        self._events = list(ip.events)
        self._vel = np.gradient(ip.p, ip.t, axis=0)
        self.end_s = float(ip.t[-1]) + 1.0
        # contiguous columns for np.interp (it copies a strided column on every call): the same values as
        # ``ip.at`` and the velocity's columns, without a copy of the whole path per control step
        self._t = np.ascontiguousarray(ip.t, dtype=float)
        self._p_cols = [np.ascontiguousarray(ip.p[:, k], dtype=float) for k in range(3)]
        self._yaw = np.ascontiguousarray(ip.yaw, dtype=float)
        self._v_cols = [np.ascontiguousarray(self._vel[:, k]) for k in range(3)]

    def due_events(self, t: float) -> list[str]:
        out = []
        while self._events and self._events[0][0] <= t:
            out.append(self._events.pop(0)[1])
        return out

    def wrench(self, t: float, T_tcp, v_tcp, w_tcp) -> np.ndarray:
        tt = self._t
        p_goal = np.array([np.interp(t, tt, c) for c in self._p_cols])  # = self.ip.at(t)
        yaw = float(np.interp(t, tt, self._yaw))
        v_goal = np.array([np.interp(t, tt, c) for c in self._v_cols])
        return self.hand.wrench(make_T(R_DOWN @ rot_z(yaw), p_goal), v_goal, T_tcp, v_tcp, w_tcp)


def pendant_decide(po, t: float, T_base_tcp) -> tuple | None:
    """`PendantOperator.decide` at sim time ``t`` [s] seeing the TCP at ``T_base_tcp`` (its yaw about the downward
    tool axis read from the rotation); shared by `run_demonstration` and the ``teacher`` node."""
    T = np.asarray(T_base_tcp, float)
    R_rel = R_DOWN.T @ T[:3, :3]  # = rot_z(yaw)
    return po.decide(t, T[:3, 3], float(np.arctan2(R_rel[1, 0], R_rel[0, 0])))


def gripper_event_opening(cell, action: str) -> float:
    """The opening [m] a gripper "close" / "open" command asks for (the ends of the gripper's range)."""
    return float(cell.params.gripper.opening_range[0 if action == "close" else 1])


def tcp_twist(kinematics, q, qd) -> tuple[np.ndarray, np.ndarray]:
    """The TCP's linear [m/s] and angular [rad/s] velocity in base axes at joints ``q``, ``qd``."""
    v = kinematics.jacobian(q, "tcp", reference="base") @ np.asarray(qd, float)
    return v[:3], v[3:]


# ---------------------------------------------------------------------------------------------------------------
# the record
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class DemonstrationRecorder:
    """Collects robot samples and gripper events in sim time and builds the `Demonstration`.

    T_tcp_object: the object's pose in the TCP frame while held (nominal grasp); object_start / object_rest: where
    the object stands before the grasp [m]."""

    method: str
    subject: str
    joint_names: tuple
    T_tcp_object: np.ndarray
    object_start: np.ndarray
    object: str = ""
    target: str = ""
    t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    T: list = field(default_factory=list)
    events: list = field(default_factory=list)

    @classmethod
    def for_task(cls, method: str, subject: str, cell, task: TaskGeometry) -> "DemonstrationRecorder":
        """The recorder of a demonstration of ``task`` (`operator.TaskGeometry`) on ``cell``: the nominal grasp
        offset, the sample's resting place, the sample's and the hole's names."""
        return cls(method, subject, tuple(cell.arm_joint_names), _T_tcp_object(task), task.T_grasp[:3, 3].copy(),
                   object=task.sample, target=task.hole)

    @property
    def release_time(self) -> float | None:
        """Time [s] of the first "open" after the first "close" (the release), or None before it."""
        tg = next((e[0] for e in self.events if e[1] == "close"), None)
        if tg is None:
            return None
        return next((e[0] for e in self.events if e[1] == "open" and e[0] >= tg), None)

    def sample(self, time: float, q, T_base_tcp) -> None:
        if self.t and time <= self.t[-1]:
            return
        self.t.append(float(time))
        self.q.append(np.asarray(q, float).copy())
        self.T.append(np.asarray(T_base_tcp, float).copy())

    def gripper(self, time: float, action: str, opening: float) -> None:
        self.events.append((float(time), action, float(opening)))

    def build(self, stamp_ns: int = 0) -> Demonstration:
        """The record. Grasp = the first close, release = the first open after it (else the last sample)."""
        if len(self.t) < 2:
            raise ValueError("a demonstration needs at least two samples")
        t = np.array(self.t)
        t0 = t[0]
        T = np.array(self.T)
        closes = [e for e in self.events if e[1] == "close"]
        tg = closes[0][0] if closes else t[-1]
        opens = [e for e in self.events if e[1] == "open" and e[0] >= tg]
        tr = opens[0][0] if opens else t[-1]
        held = (t >= tg) & (t <= tr)
        obj_held = (T @ self.T_tcp_object)[:, :3, 3]
        ig, ir = int(np.searchsorted(t, tg)), int(min(np.searchsorted(t, tr), len(t) - 1))
        ig = min(ig, len(t) - 1)
        obj = np.where(held[:, None], obj_held, np.nan)
        obj[t < tg] = obj_held[ig] if closes else self.object_start
        obj[t > tr] = obj_held[ir]
        seg = obj[ig:ir + 1]
        length = float(np.sum(np.linalg.norm(np.diff(seg, axis=0), axis=1))) if len(seg) > 1 else 0.0
        quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
        quat *= np.where(quat[:, :1] < 0, -1.0, 1.0)
        ev = [GripperEvent(time_s=e[0] - t0, action=e[1], opening=e[2]) for e in self.events if e[1] in
              ("open", "close")]
        return Demonstration(
            header=Header(stamp_ns=int(stamp_ns), frame_id="base"), method=self.method, subject=self.subject,
            joint_names=list(self.joint_names), times=t - t0, positions=np.array(self.q),
            tcp_positions=T[:, :3, 3].copy(), tcp_orientations=quat, object_positions=obj,
            gripper_events=ev, grasp_pose=Pose.from_matrix(T[ig]), release_pose=Pose.from_matrix(T[ir]),
            target_pose=Pose.from_matrix(T[ir] @ self.T_tcp_object), grasp_time_s=tg - t0, release_time_s=tr - t0,
            teach_time_s=tr - tg, object_path_length=length, object=self.object, target=self.target)


# ---------------------------------------------------------------------------------------------------------------
# running a demonstration on the sim
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TeachResult:
    """A demonstration and how it went: ``demo``; ``completed`` (the operator got through the task without the
    robot stopping), ``in_hole`` (the sim's ground truth: the sample ended in the target hole), ``reason`` (the
    robot's stop reason, if any), ``sim_time_s``, ``info`` (method-specific counters)."""

    demo: Demonstration
    completed: bool
    in_hole: bool
    reason: str
    sim_time_s: float
    info: dict = field(default_factory=dict)


def sample_in_hole(robot, cell, task: TaskGeometry, sample_index: int) -> bool:
    """Ground truth (evaluation only): the sample's axis is inside the hole's rim and its bottom below the disk's
    top face."""
    tr = robot.truth()
    return in_hole(cell, tr.sample_poses[sample_index, :3], task.hole_T[:3, 3], sample_index)


def in_hole(cell, sample_position, hole_position, sample_index: int) -> bool:
    """The sample ``sample_index`` whose centre is at ``sample_position`` [m] sits in the hole at
    ``hole_position`` [m]: its axis inside the hole's rim and its bottom 4 mm below the disk's top face
    (positions from ground truth: evaluation only)."""
    ps, hole = np.asarray(sample_position, float), np.asarray(hole_position, float)
    r_hole = cell.params.machine.hole_diameter / 2
    bottom = ps[2] - cell.sample_heights[sample_index] / 2
    return bool(np.hypot(*(ps[:2] - hole[:2])) < r_hole and bottom < cell.disk_top_z - 0.004)


def _T_tcp_object(task: TaskGeometry) -> np.ndarray:
    """The sample's centre in the TCP frame at the nominal grasp (on the tool axis)."""
    h = task.sample_height
    # the TCP is (h - min(12 mm, h - 16.5 mm)) above the sample's bottom; the centre is h/2 above the bottom
    below = h - min(0.012, h - 0.0165)
    return make_T(None, (0.0, 0.0, -(h / 2 - below)))  # TCP z points down


def teleop_hand_motion(ip, tp=None, seed: int = 0, model=None, hand_offset=(0.38, -0.10, -0.12)):
    """The operator's true arm-hand motion for an intended TCP path ``ip`` (`operator.IntendedPath`) under the
    teleoperation mapping ``tp`` (`teleop.TeleopParams`) inverted: the hand starts ``hand_offset`` [m] from the
    shoulder (transmitter axes), moves by the TCP's displacement / translation_scale (in transmitter axes) and
    turns with the tool (absolute rotation); the pinch closes over 0.4 s at a "close" event and opens at "open"."""
    from .glove import HandMotion
    from .hand_model import shared_model
    from .teleop import TeleopParams

    tp = tp or TeleopParams()
    m = model or shared_model()
    T_tx_base = inv_T(tp.T_base_tx)
    R_hand_tcp = tp.R_hand_tcp
    p_tx_hand0 = np.array(m.geometry.T_tx_shoulder) + np.asarray(hand_offset, float)
    n = len(ip.t)
    T_tx_hand = np.empty((n, 4, 4))
    for i in range(n):
        T_b_tcp = ip.T(i)
        T_tx_hand[i] = make_T(T_tx_base[:3, :3] @ T_b_tcp[:3, :3] @ R_hand_tcp.T,
                              p_tx_hand0 + T_tx_base[:3, :3] @ (ip.p[i] - ip.p[0]) / tp.translation_scale)
    pinch = np.zeros(n)
    state = 0.0
    dt = ip.t[1] - ip.t[0] if n > 1 else 1.0
    evs = list(ip.events)
    for i in range(n):
        while evs and evs[0][0] <= ip.t[i]:
            state = 1.0 if evs.pop(0)[1] == "close" else 0.0
        pinch[i] = pinch[i - 1] + np.clip(state - pinch[i - 1], -dt / 0.4, dt / 0.4) if i else 0.0
    return HandMotion.from_hand_poses(ip.t, T_tx_hand, pinch, seed=seed, model=m)


def teaching_sim(cell, seed: int = 0):
    """The `SimRobot` a demonstration runs on offline: the cell's, with MuJoCo's sleeping islands on (bodies at
    rest, like the tray's other samples, cost nothing until touched), the samples settled (50 ms)."""
    from sim.robot import SimRobot

    robot = SimRobot(cell, seed=seed, sleep=True)
    robot.step(25)  # the samples settle
    return robot


class _Sampler:
    """Records the robot into ``rec`` on the ``record_rate`` grid of sim time since ``t_start``; after a rest
    (`SimRobot.rest`) the skipped grid points get the resting pose."""

    def __init__(self, robot, rec, t_start: float, record_rate: float):
        self.robot, self.rec, self.t_start = robot, rec, float(t_start)
        self.period = 1.0 / float(record_rate)
        self.next = 0.0
        self.kin = robot.kinematics

    def __call__(self, force: bool = False, q=None, T=None) -> None:
        """Sample if due (or ``force``); ``q``, ``T``: the robot's joints and TCP pose now, if the caller has them
        (else read and computed here)."""
        t = self.robot.time - self.t_start
        if not force and t < self.next - 1e-9:
            return
        if q is None or T is None:
            q = self.robot.q()
            T = self.kin.T_base_tcp(q)
        while self.next < t - self.period + 1e-9:  # grid points passed while resting: the pose did not change
            self.rec.sample(self.next, q, T)
            self.next += self.period
        self.rec.sample(t, q, T)
        self.next = max(self.next + self.period, t + 1e-9) if not force else self.next


def _kinesthetic(robot, cell, rec, sampler, op, task, params: KinestheticParams, t_start: float) -> str:
    """The operator's hand pushes the arm in free drive along the intended path (wrench every control period,
    ``params.control_rate``); returns the robot's stop reason ('' if none)."""
    ses = KinestheticSession(op.intended_path(task), params)
    kin = robot.kinematics
    chunk = max(1, int(round(1.0 / (params.control_rate * robot.dt))))
    reason = ""
    robot.freedrive(True)
    while robot.time - t_start < ses.end_s:
        t = robot.time - t_start
        for a in ses.due_events(t):
            robot.gripper(a)
            rec.gripper(t, a, gripper_event_opening(cell, a))
        q, qd = robot.q(), robot.qd()
        v, w = tcp_twist(kin, q, qd)
        T = kin.T_base_tcp(q)
        robot.apply_wrench(ses.wrench(t, T, v, w), frame="base")
        sampler(q=q, T=T)  # the arm has not moved since q was read
        robot.step(chunk)
        if robot.stopped:
            reason = robot.status().reason
            break
    robot.apply_wrench(np.zeros(6))
    robot.freedrive(False)
    return reason


def _pendant(robot, cell, rec, sampler, op, task, t_start: float, max_time: float, tick: int) -> str:
    """The operator jogs with the pendant (`operator.PendantOperator`); between their decisions a robot at rest
    rests (`SimRobot.rest`: the time passes without integrating a static cell). Returns the stop reason."""
    from sim.robot import CommandRejected

    po = op.pendant(task)
    kin = robot.kinematics
    reason = ""
    while robot.time - t_start < max_time:
        t = robot.time - t_start
        if t >= po.t_next - 1e-9:
            cmd = pendant_decide(po, t, kin.T_base_tcp(robot.reference()[0]))
            if cmd is not None:
                if cmd[0] == "jog":
                    tw = np.zeros(6)
                    tw[cmd[1]] = cmd[2]
                    try:
                        robot.jog(tw, frame="base", dt=cmd[3])
                    except CommandRejected as e:
                        reason = e.reason
                        break
                elif cmd[0] == "gripper":
                    robot.gripper(cmd[1])
                    rec.gripper(t, cmd[1], gripper_event_opening(cell, cmd[1]))
                else:
                    break
        sampler()
        wait = po.t_next - (robot.time - t_start)
        if wait > 4 * tick * robot.dt and robot.at_rest():
            robot.rest(np.floor(wait / robot.dt) * robot.dt)
        else:
            robot.step(tick)
        if robot.stopped:
            reason = robot.status().reason
            break
    return reason


def _teleoperation(robot, cell, rec, sampler, op, task, sample: int, seed: int, t_start: float, max_time: float,
                   tick: int,
                   teleop_params, glove_params, fusion_params, visual_gain: float, visual_delay: float,
                   visual_period: float, visual_zone: float) -> tuple[str, dict]:
    """Glove emulator -> FusionIK -> TeleopMapping -> servo / gripper, the sim advanced ``tick`` steps at a time
    (the sim_robot node's tick: commands take effect at its boundaries), the operator closing a slow visual loop
    near the grasp and the release. Returns (stop reason, counters)."""
    from sim.robot import CommandRejected

    from .fusion import FusionIK, FusionParams
    from .glove import GloveEmulator, GloveParams
    from .hand_model import shared_model
    from .teleop import TeleopMapping, TeleopParams

    kin = robot.kinematics
    tp = teleop_params or TeleopParams()
    ip = op.intended_path(task)
    mapping = TeleopMapping(cell, tp, kinematics=kin)
    m = shared_model()
    motion = teleop_hand_motion(ip, tp, seed=seed, model=m)
    glove = GloveEmulator(motion, glove_params or GloveParams(), seed=seed + 1, t0_ns=int(round(t_start * 1e9)),
                          model=m)
    fus = FusionIK(fusion_params or FusionParams(), m)
    closed, stops, reason = False, 0, ""
    # the operator watches the robot (the sim's truth stands for their eyes) and corrects near the grasp and the release
    eyes = OperatorEyes(ip, task, gain=visual_gain, delay=visual_delay, period=visual_period, zone=visual_zone)
    R_tx_base = tp.T_base_tx[:3, :3].T
    o_close = 0.5 * (tp.opening_range[0] + tp.opening_range[1])
    k = 0
    while not glove.finished or robot.time - t_start < ip.t[-1] + 1.0:
        now_ns = int(round(robot.time * 1e9))
        q = robot.q()
        mapping.on_joint_states(q, now_ns)
        t_rel = robot.time - t_start
        if t_rel >= eyes.t_next - 1e-9:
            corr = eyes.look(t_rel, kin.T_base_tcp(q)[:3, 3], robot.sample_poses()[sample, :3])
            if corr is not None:
                glove.hand_shift = R_tx_base @ corr / tp.translation_scale
        # the frames due this tick: the robot takes the last servo target of a tick, so only the newest Liberty
        # frame (with the newest IMU frame before it) drives it; fusion and mapping run once a tick
        frames = glove.poll(now_ns)
        last = next((i for i in range(len(frames) - 1, -1, -1) if frames[i][0] == "liberty"), None)
        if last is None:
            frames_imu = [f for f in frames if f[0] == "imu"]
            if frames_imu:
                fus.on_imu(frames_imu[-1][1])
            frames = []
        else:
            imu = next((frames[i][1] for i in range(last - 1, -1, -1) if frames[i][0] == "imu"), None)
            if imu is not None:
                fus.on_imu(imu)
            later = [f[1] for f in frames[last + 1:] if f[0] == "imu"]
            frames = [frames[last]]
        for _, msg in frames:
            q_f = fus.track(msg)
            if q_f is None:
                continue
            tips = fus.fingertips_tx(q_f)[:, :3, 3]
            for name, cmd in mapping.on_hand(msg.header.stamp_ns, fus.T_tx_hand, tips[0], tips[1]):
                try:
                    if name == "servo":
                        robot.servo(cmd.position)
                    elif name == "gripper":
                        robot.gripper(cmd.position, force=cmd.force)
                        if (cmd.position < o_close) != closed:
                            closed = not closed
                            rec.gripper(robot.time - t_start, "close" if closed else "open", cmd.position)
                except CommandRejected:
                    pass
        if last is not None and later:
            fus.on_imu(later[-1])
        for name, cmd in mapping.on_clock(now_ns):
            robot.stop(cmd.reason)
            stops += 1
        sampler()
        robot.step(tick)
        k += 1
        if robot.stopped and "contact" in robot.status().reason:
            reason = robot.status().reason
            break
        if robot.time - t_start > max_time:
            break
    return reason, {"ik_rejected": mapping.rejected, "workspace_clamped": mapping.clamped,
                    "bridged_frames": fus.bridged_frames, "stops": stops}


def run_demonstration(cell, subject: Subject, method: str, seed: int = 0, sample: int = 4,
                      record_rate: float = 125.0, kinesthetic: KinestheticParams = KinestheticParams(),
                      teleop_params=None, glove_params=None, fusion_params=None,
                      max_time: float = 240.0, visual_gain: float = 1.5, visual_delay: float = 0.25,
                      visual_period: float = 0.1, visual_zone: float = 0.06, tick_s: float = 0.008) -> TeachResult:
    """One demonstration of ``subject`` teaching ``method`` on a fresh `teaching_sim` of ``cell``; deterministic in
    ``seed``. Teleoperation and the pendant drive the sim ``tick_s`` [s] at a time (the sim_robot node's 125 Hz
    tick), the kinesthetic hand at its ``control_rate``. Teleoperation closes the operator's visual loop near the
    grasp and the release (within ``visual_zone`` [m] of them): every ``visual_period`` [s] they add
    ``visual_gain`` [1/s] x period x the tool's position error seen ``visual_delay`` [s] ago to their hand's
    position (up to 20 mm)."""
    if method not in ("kinesthetic", "teleoperation", "pendant"):
        raise ValueError(f"unknown method {method!r}")
    robot = teaching_sim(cell, seed=seed)
    task = TaskGeometry.from_cell(cell, sample=sample)
    op = OperatorModel(subject, method, seed=seed)
    rec = DemonstrationRecorder.for_task(method, subject.name, cell, task)
    t_start = robot.time
    sampler = _Sampler(robot, rec, t_start, record_rate)
    tick = max(1, int(round(tick_s / robot.dt)))
    info: dict = {}
    if method == "kinesthetic":
        reason = _kinesthetic(robot, cell, rec, sampler, op, task, kinesthetic, t_start)
    elif method == "pendant":
        reason = _pendant(robot, cell, rec, sampler, op, task, t_start, max_time, tick)
    else:
        reason, info = _teleoperation(robot, cell, rec, sampler, op, task, sample, seed, t_start, max_time, tick,
                                      teleop_params, glove_params, fusion_params, visual_gain, visual_delay,
                                      visual_period, visual_zone)
    sampler(force=True)
    robot.rest(0.5)
    demo = rec.build(stamp_ns=int(round(t_start * 1e9)))
    completed = not reason and any(e.action == "open" for e in demo.gripper_events)
    return TeachResult(demo=demo, completed=completed, in_hole=sample_in_hole(robot, cell, task, sample),
                       reason=reason, sim_time_s=robot.time, info=info)


def teach_once(cell, method: str, subject, seed: int = 0, sample: int = 4, **kw) -> TeachResult:
    """One demonstration for a study: ``cell`` a `sim.cell.Cell` or a pipeline's ``cell:`` section (a dict, as
    `sim.cell.cell_from_section` takes it), ``method`` "kinesthetic" | "teleoperation" (or "teleop") | "pendant",
    ``subject`` a `operator.Subject`, its name (``SUBJECTS``) or an index into ``SUBJECTS`` (cycled), ``seed`` the
    operator's and the sim's seed; the other keywords go to `run_demonstration`. Returns the `TeachResult`:
    ``.demo`` is the `pbd.Demonstration` (``teach_time_s`` grasp to release [s], ``object_path_length`` [m], joint
    path and gripper events for replay), ``.in_hole`` the sim's truth at its end."""
    if isinstance(cell, dict):
        from sim.cell import cell_from_section

        cell = cell_from_section(cell)
    if method == "teleop":
        method = "teleoperation"
    if isinstance(subject, str):
        names = [s.name for s in SUBJECTS]
        if subject not in names:
            raise ValueError(f"unknown subject {subject!r}: one of {names}")
        subject = SUBJECTS[names.index(subject)]
    elif isinstance(subject, (int, np.integer)):
        subject = SUBJECTS[int(subject) % len(SUBJECTS)]
    return run_demonstration(cell, subject, method, seed=int(seed), sample=sample, **kw)


def replay(cell, demo: Demonstration, sample: int = 4, seed: int = 0, jitter: float | None = None,
           tick_s: float = 0.008, disk_angle: float | None = None) -> dict:
    """Direct replay of ``demo`` on a fresh sim of ``cell``: the recorded joint positions streamed as servo
    targets at their recorded times (``tick_s`` [s] at a time, as the sim_robot node ticks), the gripper events
    at theirs; while the record stands still and the robot is at rest, it rests (`SimRobot.rest`). The sample
    stands where the tray's placement tolerance puts it this time: moved by a seeded offset of up to ``jitter``
    [m] (default the tray's ``position_jitter``) in x and y. ``disk_angle`` [rad]: the carrier disk stopped there
    first (a new polishing cycle; None: as described). Returns {"in_hole", "stopped", "reason",
    "sample_offset_m"}; with ``disk_angle``, in_hole means in any of the disk's holes (ground truth)."""
    import mujoco

    from sim.robot import CommandRejected, SimRobot

    rng = np.random.default_rng(seed)
    jitter = cell.params.tray.position_jitter if jitter is None else float(jitter)
    robot = SimRobot(cell, seed=seed, sleep=True)
    m, d = robot.model, robot.data
    fj = m.joint(f"{cell.sample_body_names[sample]}_free")
    off = rng.uniform(-jitter, jitter, 2)
    d.qpos[fj.qposadr[0]:fj.qposadr[0] + 2] += off
    mujoco.mj_forward(m, d)
    task = TaskGeometry.from_cell(cell, sample=sample)
    if disk_angle is not None:
        robot.next_cycle(disk_angle)
    robot.step(25)
    t_start = robot.time
    times, Q = np.asarray(demo.times), np.asarray(demo.positions)
    # the record's next change after each sample (a resting arm's record moves by far less than 1e-6 rad)
    moves = np.nonzero(np.any(np.abs(np.diff(Q, axis=0)) > 1e-6, axis=1))[0] + 1
    ev = sorted(((e.time_s, e.action) for e in demo.gripper_events))
    tick = max(1, int(round(tick_s / robot.dt)))
    k = 0
    reason = ""
    try:
        robot.servo(Q[0])
        while robot.time - t_start < times[-1] + 0.5:
            t = robot.time - t_start
            while ev and ev[0][0] <= t:
                robot.gripper(ev.pop(0)[1])
            kk = int(np.searchsorted(times, t, side="right") - 1)
            if kk > k:
                k = kk
                robot.servo(Q[k])
            j = int(np.searchsorted(moves, k, side="right"))
            t_next = min(times[moves[j]] if j < len(moves) else times[-1] + 0.5, ev[0][0] if ev else np.inf)
            if t_next - t > 4 * tick * robot.dt and robot.at_rest():
                robot.rest(np.floor((t_next - t) / robot.dt) * robot.dt)
            else:
                robot.step(tick)
            if robot.stopped:
                reason = robot.status().reason
                break
    except CommandRejected as e:
        reason = e.reason
    robot.rest(0.5)
    if disk_angle is None:
        inside = sample_in_hole(robot, cell, task, sample)
    else:
        tr = robot.truth()
        inside = any(in_hole(cell, tr.sample_poses[sample, :3], h[:3], sample) for h in tr.hole_poses)
    return {"in_hole": inside, "stopped": bool(reason), "reason": reason, "sample_offset_m": float(np.hypot(*off))}


__all__ = ["teach_once", "teaching_sim", "KinestheticParams", "KinestheticTeacher", "KinestheticSession",
           "pendant_decide", "tcp_twist",
           "gripper_event_opening", "in_hole", "DemonstrationRecorder", "TeachResult", "run_demonstration",
           "replay", "sample_in_hole", "SUBJECTS"]
