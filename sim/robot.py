"""The simulated robot cell as plain logic (no bus, no wall clock): `SimRobot`.

`SimRobot(cell, seed)` steps MuJoCo with the cell's UR5 under joint position servos, the adaptive gripper and the
scene, at the cell's time step (``CellParams.timestep``, the one source: the cell description, its ``Cell.id`` and
the sim cannot disagree); commands are validated and either take effect or raise `CommandRejected` naming the
joint, value and limit, leaving the robot untouched. Outputs are the schemas' messages (stamped with sim time,
frame ``base``; ``truth`` and ``ee_pose`` are bundles of them); trajectories are `sim.motion`'s. Time is sim time [s] (``SimRobot.time``), advanced only by `step`.

Units and frames: m, rad, s, N, N m; poses in the robot base frame (= MuJoCo world, see `sim.kinematics`) as
position (x, y, z) [m] + quaternion (w, x, y, z).

Modes (``status().mode``): "hold" (servo to a fixed position), "trajectory", "servo" (streamed joint targets),
"jog" (Cartesian TCP twist integrated at the commanded rate, see `SimRobot.jog`), "freedrive" (gravity compensated,
position gains off, only damping: an external wrench moves the arm) and "stopped" (holds where it was stopped, by
`stop` or by an unexpected contact; any valid motion command resumes). Servo tracking: the joint servo set point is
``q_d + (kv/kp) qdot_d`` so the servo's damping term acts on the velocity error (velocity feed-forward).

Unexpected contact (checked every step) follows the one contact rule of `sim.collision.unexpected_contacts`, the
same the planners' collision model uses: contacts involving the robot or the sample held between both pads, except
finger/pad geoms on that held sample (fingers/pads on any other sample are unexpected, so are the held sample's
contacts with the world). When the summed normal force of one unexpected geom pair exceeds
``RobotParams.contact_force_threshold`` the robot stops and holds; ``status().reason`` says which pair and how
hard. Pairs already pressing when a new motion command arrives are acknowledged: they re-trigger only if their
force grows by more than the threshold over its value at that moment (or after they separate and touch again), so
the robot can be moved out of a contact but not pushed further into it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from schemas import GripperState, Header, JointState, Pose, RobotStatus, SceneState
from schemas.geometry import pose_from_T
from sim.cell import Cell, disk_angle_of, set_disk_angle
from sim.collision import geom_sets, unexpected_contacts
from sim.kinematics import Kinematics
from sim.motion import HermiteTrajectory, limit_violation, pchip_velocities


_ZEROS6 = np.zeros(6)
_ZEROS6.flags.writeable = False  # shared: the zero velocity of a hold
_GRASP_NORMAL_COS = 0.5  # a finger/pad contact holds a sample if its normal is within 60 deg of the closing axis
_JOG_DAMPING = 1e-2  # damping of the jog's pseudo-inverse (m or rad): bounded joint rates near singularities
_JOG_LIMIT_MARGIN = 2e-3  # [rad] a jog brakes to a stop this far inside the joint position limits


# Bounds on what one command may ask (refused up front, with the reason, before any work):
MAX_TRAJECTORY_POINTS = 10_000  # knots of one trajectory: each is checked against the limits at receipt (~10 us
#                                 a knot here), so this bounds the handler at ~0.1 s; plan longer motions in pieces
MAX_DISK_ANGLE = 1000.0  # [rad] |angle| of a cycle command; MuJoCo calls |qpos| > 1e10 unstable and resets itself
_UNSTABLE = tuple(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                   mujoco.mjtWarning.mjWARN_BADQACC))


class SimUnstable(RuntimeError):
    """MuJoCo found NaN, inf or a huge value in the state and reset the simulation (its own recovery): the sim is
    no longer the one the nodes saw. Raised by :meth:`SimRobot.step` right after the step where it happened, so
    the failure is loud (the node exits and the pipeline's restart policy applies) rather than a silent jump."""


class CommandRejected(ValueError):
    """A command failed validation; ``reason`` says which joint/value/limit. The robot state is unchanged."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


# ---------------------------------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------------------------------


def _header(t: float, frame: str = "base") -> Header:
    return Header(stamp_ns=int(round(t * 1e9)), frame_id=frame)


@dataclass(frozen=True)
class EEPose:
    """Flange (``tool0``) and TCP poses in the base frame."""

    time: float
    flange: Pose
    tcp: Pose


@dataclass(frozen=True)
class ContactInfo:
    """An active contact: geom and body names, signed distance [m] (< 0: penetration), normal force [N], and
    position (3,) [m] in the base frame (MuJoCo's contact point, midway between the two surfaces)."""

    geom1: str
    geom2: str
    body1: str
    body2: str
    distance: float
    normal_force: float
    position: np.ndarray


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth for evaluation only (DESIGN.md rule 6): sample poses (n, 7), hole poses (n_holes, 7) (hole frame
    on the disk top, z up), disk_angle [rad], all active contacts."""

    time: float
    sample_names: tuple[str, ...]
    sample_poses: np.ndarray
    hole_names: tuple[str, ...]
    hole_poses: np.ndarray
    disk_angle: float
    contacts: tuple[ContactInfo, ...]


# ---------------------------------------------------------------------------------------------------------------
# the robot
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class _Servo:
    target: np.ndarray
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray = field(default_factory=lambda: np.zeros(6))


@dataclass
class _Jog:
    """A running jog: the commanded twist (6,) in ``frame`` until sim time ``t_end`` [s], and the joint set point
    (position q, velocity v, acceleration a) it integrates."""

    twist: np.ndarray
    frame: str
    t_end: float
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray = field(default_factory=lambda: np.zeros(6))


@dataclass
class _Command:
    mode: str = "hold"
    q_hold: np.ndarray = field(default_factory=lambda: np.zeros(6))
    traj: HermiteTrajectory | None = None
    servo: _Servo | None = None
    jog: _Jog | None = None


class SimRobot:
    """The simulated cell: UR5 + adaptive gripper + D435 mount + scene, stepped in sim time.

    seed: seeds the generator that draws the next cycles' disk angles (`next_cycle`); the initial scene comes from
    the cell (whose own seed drew the first angle and the samples). The time step is the cell's
    (``CellParams.timestep``); it must be positive and at most half the contact time constant
    (``ContactParams.solref[0]``), else ``ValueError``.
    jog_max_linear [m/s] / jog_max_angular [rad/s]: largest accepted jog twist. jog_linear_acceleration [m/s^2] /
    jog_angular_acceleration [rad/s^2]: how fast a jog's TCP twist ramps in, out and between streamed jog
    commands (the joint acceleration limits apply as well). max_wrench_force [N] / max_wrench_torque [N m]:
    largest accepted external wrench. sleep: let MuJoCo put bodies at rest to sleep (``mjENBL_SLEEP``: an island
    whose every dof stays below ``opt.sleep_tolerance`` is not integrated, and its contacts with static geoms are
    not computed, until something awake touches it); a resting cell (the tray's other samples) then costs a tenth.
    """

    def __init__(self, cell: Cell, seed: int = 0, *, jog_max_linear: float = 0.25, jog_max_angular: float = 1.0,
                 jog_linear_acceleration: float = 1.0, jog_angular_acceleration: float = 5.0,
                 max_wrench_force: float = 200.0, max_wrench_torque: float = 30.0, sleep: bool = False):
        ts, tc = float(cell.params.timestep), float(cell.params.contact.solref[0])
        if not (np.isfinite(ts) and ts > 0 and (tc <= 0 or 2 * ts <= tc + 1e-15)):
            raise ValueError(f"CellParams.timestep {ts} s: must be > 0 and <= ContactParams.solref[0] / 2 = "
                             f"{tc / 2} s (contact time constant >= 2 time steps)")
        for nm, val in (("jog_linear_acceleration", jog_linear_acceleration),
                        ("jog_angular_acceleration", jog_angular_acceleration)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{nm} must be > 0, got {val}")
        self.cell = cell
        self.rng = np.random.default_rng(seed)
        self.model = cell.model()
        if not np.isclose(self.model.opt.timestep, ts, rtol=1e-8, atol=0.0):
            raise ValueError(f"the cell's model has timestep {self.model.opt.timestep} s, CellParams.timestep {ts} s")
        if sleep:
            self.model.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        self.data = mujoco.MjData(self.model)
        cell.reset_data(self.model, self.data)
        m = self.model
        rp, gp = cell.params.robot, cell.params.gripper
        self.jog_max_linear, self.jog_max_angular = float(jog_max_linear), float(jog_max_angular)
        self.jog_linear_acceleration = float(jog_linear_acceleration)
        self.jog_angular_acceleration = float(jog_angular_acceleration)
        self.max_wrench_force, self.max_wrench_torque = float(max_wrench_force), float(max_wrench_torque)
        self.names = cell.arm_joint_names
        self.lower, self.upper = cell.joint_position_lower, cell.joint_position_upper
        self.vmax, self.amax = cell.joint_velocity_limit, cell.joint_acceleration_limit
        # [rad/s] the largest change of a joint's set point velocity in one step
        self._amax_dt = self.amax * float(self.model.opt.timestep)
        self._qadr = np.array([m.joint(j).qposadr[0] for j in self.names])
        self._dadr = np.array([m.joint(j).dofadr[0] for j in self.names])
        self._act = np.array([m.actuator(j).id for j in self.names])
        self._kp = np.array(rp.kp, dtype=float)
        self._kv = np.array(rp.kv, dtype=float)
        self._kv_over_kp = self._kv / self._kp
        self._grip_act = m.actuator(cell.gripper_actuator).id
        self._finger_qadr = m.joint(cell.finger_joint_names[0]).qposadr[0]
        self._flange_site = m.site(cell.flange_site).id
        self._tcp_site = m.site(cell.tcp_site).id
        self._tcp_body = m.site_bodyid[self._tcp_site]
        self._grip_lo, self._grip_hi = gp.opening_range
        self._grip_target = float(self.data.ctrl[self._grip_act])  # half opening [m]
        self._grip_ctrl = self._grip_target
        m.actuator_forcerange[self._grip_act] = (-gp.default_force, gp.default_force)
        self._wrench = np.zeros(6)
        self._wrench_on = False  # any(self._wrench): checked every step
        self._wrench_frame = "base"
        self._qfrc_dirty = True  # qfrc_applied may hold a wrench: zero it before the next step
        self._dt = float(self.model.opt.timestep)
        self._grip_step = gp.speed / 2 * self._dt  # [m] the finger set point's largest move per step
        self._kin: Kinematics | None = None
        self.sets = geom_sets(m, cell)
        self._pad_side = np.full(m.ngeom, -1)  # 0: left finger/pad geom, 1: right, -1: neither
        for side, name in enumerate(("left", "right")):
            for b in (f"pad_{name}", f"finger_{name}"):
                self._pad_side[m.geom_bodyid == m.body(b).id] = side
        self._finger_bodies = (m.body("finger_left").id, m.body("finger_right").id)
        # geoms a grasp contact has at either end (a finger/pad or a sample), as lists for the few such contacts
        self._grasp_geom = (self._pad_side >= 0) | (self.sets["sample_index"] >= 0)
        self._pad_side_l = self._pad_side.tolist()
        self._sample_index_l = self.sets["sample_index"].tolist()
        self._acknowledged: dict[tuple[int, int], float] = {}
        self._reason = ""
        self._cmd = _Command(mode="hold", q_hold=self.data.qpos[self._qadr].copy())
        self._acc_full = np.zeros(m.nv)
        self._tau_full = np.zeros(m.nv)
        movable = [b for b in range(1, m.nbody) if m.body_weldid[b] != 0]
        self._movable = np.array(movable)
        self._movable_names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in movable)
        self._sample_bodies = np.array([m.body(s).id for s in cell.sample_body_names])
        self._hole_sites = np.array([m.site(s).id for s in cell.hole_site_names])
        self._touch = self.sets["robot"] | self.sets["grip"]  # a contact without these is no robot's business
        self._apply_ctrl(self._cmd.q_hold, np.zeros(6))
        self._synced_time = self.data.time
        self._sample_adr = [(m.joint(f"{s}_free").qposadr[0], m.joint(f"{s}_free").dofadr[0])
                            for s in cell.sample_body_names]
        self._sample_qpos0 = [self.data.qpos[a:a + 7].copy() for a, _ in self._sample_adr]  # their tray places

    # ---------------------------------------------------------------- basics
    @property
    def time(self) -> float:
        """Sim time [s]."""
        return float(self.data.time)

    @property
    def dt(self) -> float:
        """Time step [s] (the cell's ``CellParams.timestep``)."""
        return self._dt

    @property
    def kinematics(self) -> Kinematics:
        """The pinocchio kinematics of the same cell (created on first use)."""
        if self._kin is None:
            self._kin = Kinematics(self.cell)
        return self._kin

    def q(self) -> np.ndarray:
        """Measured arm joint positions [rad]."""
        return self.data.qpos[self._qadr].copy()

    def qd(self) -> np.ndarray:
        """Measured arm joint velocities [rad/s]."""
        return self.data.qvel[self._dadr].copy()

    def reference(self, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The commanded (position [rad], velocity [rad/s]) at sim time ``t`` [s] (default now). For a future ``t``
        this is where the running trajectory will be (what a preempting trajectory's first point must match); in
        the other modes it is the current set point."""
        return self._reference(self.time if t is None else float(t))

    def _reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        c = self._cmd
        if c.mode == "trajectory" and c.traj is not None:
            p, v, _ = c.traj.evaluate(t)
            return p, v
        if c.mode == "servo" and c.servo is not None:
            return c.servo.q.copy(), c.servo.v.copy()
        if c.mode == "jog" and c.jog is not None:
            return c.jog.q.copy(), c.jog.v.copy()
        if c.mode == "freedrive":
            return self.q(), self.qd()
        return c.q_hold.copy(), np.zeros(6)

    def _apply_ctrl(self, q_d: np.ndarray, qd_d: np.ndarray, qdd_d: np.ndarray | None = None) -> None:
        """Servo set points: position + velocity feed-forward, plus inertial feed-forward M(q) qdd_d / kp (mass
        matrix of the last step) when an acceleration is given."""
        u = q_d + self._kv_over_kp * qd_d
        if qdd_d is not None and qdd_d.any():
            self._acc_full[self._dadr] = qdd_d
            mujoco.mj_mulM(self.model, self.data, self._tau_full, self._acc_full)
            u = u + self._tau_full[self._dadr] / self._kp
        self.data.ctrl[self._act] = u

    # ---------------------------------------------------------------- stepping
    def step(self, n: int = 1) -> None:
        """Advance the sim by ``n`` time steps. Raises :class:`SimUnstable` if MuJoCo reset the state."""
        d, m = self.data, self.model
        dt = self._dt
        warn = d.warning
        bad0 = sum(warn[i].number for i in _UNSTABLE)
        grip_step = self._grip_step
        act = self._act
        for _ in range(int(n)):
            # the servo force over [t, t + dt] is computed from the state at t, so set points are those of time t
            t_now = d.time
            c = self._cmd
            mode = c.mode
            if mode == "trajectory":
                p, v, a = c.traj.evaluate(t_now)
                self._apply_ctrl(p, v, a)
                if t_now >= c.traj.t[-1]:
                    c.mode, c.q_hold, c.traj = "hold", c.traj.p[-1].copy(), None
            elif mode == "servo":
                self._advance_servo(c.servo, dt)
            elif mode == "jog":
                jg = c.jog
                self._apply_ctrl(jg.q, jg.v, jg.a)
                if self._advance_jog(jg, t_now, dt):
                    c.mode, c.q_hold, c.jog = "hold", jg.q.copy(), None
            elif mode == "freedrive":
                d.ctrl[act] = d.qpos[self._qadr]
            else:
                self._apply_ctrl(c.q_hold, _ZEROS6)
            # gripper set point ramps at the gripper speed (opening rate -> half per finger)
            dg = self._grip_target - self._grip_ctrl
            self._grip_ctrl += -grip_step if dg < -grip_step else (grip_step if dg > grip_step else dg)
            d.ctrl[self._grip_act] = self._grip_ctrl
            # external wrench at the TCP
            if self._qfrc_dirty:
                d.qfrc_applied[:] = 0.0
                self._qfrc_dirty = False
            if self._wrench_on:
                f, tq = self._wrench[:3], self._wrench[3:]
                if self._wrench_frame == "tool":
                    R = d.site_xmat[self._tcp_site].reshape(3, 3)
                    f, tq = R @ f, R @ tq
                mujoco.mj_applyFT(m, d, f, tq, d.site_xpos[self._tcp_site], self._tcp_body, d.qfrc_applied)
                self._qfrc_dirty = True
            t_before = d.time
            mujoco.mj_step(m, d)
            if d.time < t_before:  # MuJoCo reset the state (its counters are checked once per call, below)
                self._unstable(t_before)
            self._monitor_contacts()
        if sum(warn[i].number for i in _UNSTABLE) != bad0:
            self._unstable(d.time)

    def _advance_servo(self, sv: _Servo, dt: float) -> None:
        """Servo mode, one step: the set point's control, then the set point moved towards the target, velocity
        and acceleration limited, without overshoot."""
        self._apply_ctrl(sv.q, sv.v, sv.a)
        e = sv.target - sv.q
        amax_dt = self._amax_dt
        v_des = np.sign(e) * np.minimum(self.vmax, np.sqrt(2.0 * self.amax * np.abs(e)))
        v_new = sv.v + np.minimum(np.maximum(v_des - sv.v, -amax_dt), amax_dt)
        step_q = v_new * dt
        arrive = np.abs(step_q) >= np.abs(e)
        q_new = np.where(arrive, sv.target, sv.q + step_q)
        v_new = np.where(arrive, np.where(np.abs(v_new) <= amax_dt, 0.0, v_new), v_new)
        sv.a = (v_new - sv.v) / dt
        sv.q, sv.v = q_new, v_new

    def at_rest(self, tol: float = 1e-3) -> bool:
        """Nothing moves and nothing is driven to: mode hold or stopped, or a servo whose set point has arrived at
        its target; the gripper's set point at its target; no external wrench; every dof (arm, fingers, samples,
        disk) slower than ``tol`` [rad/s or m/s]."""
        c = self._cmd
        if c.mode == "servo":
            sv = c.servo
            if sv is None or np.any(sv.v) or not np.array_equal(sv.q, sv.target):
                return False
        elif c.mode not in ("hold", "stopped"):
            return False
        return (abs(self._grip_ctrl - self._grip_target) < 1e-12 and not self._wrench_on
                and float(np.max(np.abs(self.data.qvel))) < tol)

    def rest(self, duration: float, tol: float = 1e-3, settle_steps: int = 10) -> int:
        """Let ``duration`` [s] of sim time pass (whole steps, as `step`). Once the cell has stayed `at_rest`
        (``tol``) for ``settle_steps`` consecutive steps it is a static equilibrium: the rest of the time passes
        without integrating (the clock advances, the state would not change; any command ends it as usual).
        Returns the number of steps skipped that way."""
        n = int(round(float(duration) / self.dt))
        still = 0
        while n > 0:
            if still >= settle_steps:
                self.data.time += n * self.dt
                return n
            self.step()
            n -= 1
            still = still + 1 if self.at_rest(tol) else 0
        return 0

    def _unstable(self, t: float) -> None:
        names = [mujoco.mjtWarning(i).name for i in _UNSTABLE if self.data.warning[i].number]
        for i in _UNSTABLE:  # MuJoCo sets, not adds, the count at its reset: clear it so the next one shows
            self.data.warning[i].number = 0
        self._halt(f"simulation unstable at t={t:.4f} s ({', '.join(names) or 'time went back'}): MuJoCo reset it")
        raise SimUnstable(f"sim: MuJoCo found NaN/inf/huge values in the state at t={t:.4f} s "
                          f"({', '.join(names) or 'time went back'}) and reset the simulation; stopping")

    def _jog_rates(self, q: np.ndarray, twist: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """(J (6, 6), qdot (6,) [rad/s]): the TCP Jacobian at ``q`` in ``frame`` and the joint rates of ``twist``
        from its damped pseudo-inverse, scaled uniformly so that no joint exceeds its velocity limit."""
        J = self.kinematics.jacobian(q, "tcp", reference=frame)
        qd = J.T @ np.linalg.solve(J @ J.T + _JOG_DAMPING**2 * np.eye(6), twist)
        scale = float(np.max(np.abs(qd) / self.vmax))
        if scale > 1.0:
            qd = qd / scale
        return J, qd

    def _advance_jog(self, jg: _Jog, t: float, dt: float) -> bool:
        """Advance the jog set point from ``t`` to ``t + dt``; True once the jog has ended and come to rest.

        While ``t < t_end`` the desired joint rates are those of the twist at the current set point (re-solved
        every step, so the TCP follows the Cartesian axis, not a joint-space line); after ``t_end`` they are zero.
        The set point's velocity moves towards them by a uniformly scaled step that respects the joint
        acceleration limits and the jog's TCP acceleration limits, so the path stays on the axis while ramping; a
        ramp-out after ``t_end`` mirrors the ramp-in, so the distance travelled is the commanded twist times its
        duration. Near a joint position limit all joints are slowed alike so that the joint brakes (at its
        acceleration limit) to a stop ``_JOG_LIMIT_MARGIN`` short of the limit."""
        active = t < jg.t_end - 1e-12
        if active:
            J, qd_des = self._jog_rates(jg.q, jg.twist, jg.frame)
        else:
            J, qd_des = self.kinematics.jacobian(jg.q, "tcp", reference=jg.frame), np.zeros(6)
        # acceleration-limited, uniformly scaled change of the set point velocity
        dv = qd_des - jg.v
        dtw = J @ dv  # the TCP twist change it makes
        need = np.concatenate([np.abs(dv) / (self.amax * dt),
                               [np.linalg.norm(dtw[:3]) / (self.jog_linear_acceleration * dt),
                                np.linalg.norm(dtw[3:]) / (self.jog_angular_acceleration * dt)]])
        v_new = jg.v + dv / max(1.0, float(np.max(need)))
        # joint position limits: every joint must still be able to stop (braking at its acceleration limit) a
        # margin short of its limit (the servo's tracking error while braking); slow all joints alike
        room = np.where(v_new > 0, self.upper - jg.q, np.where(v_new < 0, jg.q - self.lower, np.inf))
        v_cap = np.sqrt(2.0 * self.amax * np.clip(room - _JOG_LIMIT_MARGIN, 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(v_new != 0, v_cap / np.abs(v_new), np.inf)
        v_new = v_new * min(1.0, float(np.min(ratio)))
        q_new = jg.q + 0.5 * (jg.v + v_new) * dt
        clipped = (q_new < self.lower) | (q_new > self.upper)
        if np.any(clipped):  # safety net: the set point never leaves the joint range
            q_new = np.clip(q_new, self.lower, self.upper)
            v_new = np.where(clipped, 0.0, v_new)
        jg.a = (v_new - jg.v) / dt
        jg.q, jg.v = q_new, v_new
        return not active and not np.any(v_new)

    def _unexpected_pairs(self) -> dict[tuple[int, int], float]:
        """Geom pairs of unexpected contacts (`sim.collision.unexpected_contacts`, the rule the planners' collision
        model uses, with the sample held between both pads) and their summed normal force [N] (forces computed only
        for those)."""
        d = self.data
        n = d.ncon
        if n == 0:
            return {}
        con = d.contact
        g1, g2 = con.geom1[:n], con.geom2[:n]
        touch = self._touch
        if not (touch[g1].any() or touch[g2].any()):
            return {}  # nothing touches the robot, so no sample is held either: none is unexpected
        idx = np.flatnonzero(unexpected_contacts(g1, g2, self.sets, self._grasped_index(g1, g2)))
        out: dict[tuple[int, int], float] = {}
        if not len(idx):
            return out
        f6 = np.zeros(6)
        m = self.model
        for i, a, b in zip(idx.tolist(), g1[idx].tolist(), g2[idx].tolist()):
            mujoco.mj_contactForce(m, d, i, f6)
            key = (a, b) if a <= b else (b, a)
            out[key] = out.get(key, 0.0) + float(f6[0])
        return out

    def _monitor_contacts(self) -> None:
        pairs = self._unexpected_pairs()
        if not pairs and not self._acknowledged:
            return  # the common case, every step: nothing unexpected, nothing acknowledged
        thr = self.cell.params.robot.contact_force_threshold
        # an acknowledged pair is exempt only up to its force at acknowledgement + the threshold, until it separates
        self._acknowledged = {k: v for k, v in self._acknowledged.items() if k in pairs}
        over = {k: f for k, f in pairs.items() if f > max(thr, self._acknowledged.get(k, 0.0))}
        if over and self._cmd.mode != "stopped":
            (g1, g2), f = max(over.items(), key=lambda kv: kv[1])
            name = lambda g: mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g)  # noqa: E731
            self._halt(f"unexpected contact {name(g1)} / {name(g2)}: {f:.1f} N > {thr:.1f} N at t={self.time:.3f} s")

    def _halt(self, reason: str) -> None:
        self._cmd = _Command(mode="stopped", q_hold=self.q())
        self._reason = reason
        self._restore_gains()

    def _begin_motion(self) -> None:
        """A valid motion command arrived: acknowledge contacts pressing now, leave freedrive/stopped."""
        thr = self.cell.params.robot.contact_force_threshold
        self._acknowledged = {k: f + thr for k, f in self._unexpected_pairs().items()}
        self._restore_gains()

    # ---------------------------------------------------------------- validation helpers
    def _check_finite(self, what: str, x: np.ndarray) -> None:
        bad = ~np.isfinite(x)
        if np.any(bad):
            idx = np.argwhere(bad)[0]
            j = self.names[idx[-1]] if x.ndim >= 1 and x.shape[-1] == 6 else f"index {tuple(idx)}"
            raise CommandRejected(f"{what}: non-finite value {x[tuple(idx)]} for {j}")

    def _check_q_limits(self, what: str, q: np.ndarray, t: np.ndarray | None = None) -> None:
        q2 = np.atleast_2d(q)
        lo = q2 < self.lower - 1e-12
        hi = q2 > self.upper + 1e-12
        for bad, lim, word in ((lo, self.lower, "below lower"), (hi, self.upper, "above upper")):
            if np.any(bad):
                k, j = np.argwhere(bad)[0]
                at = f" at t={t[k]:.4f} s" if t is not None else ""
                raise CommandRejected(f"{what}: {self.names[j]} position {q2[k, j]:.6f} rad is {word} limit "
                                      f"{lim[j]:.6f} rad{at}")

    # ---------------------------------------------------------------- commands
    def set_trajectory(self, times, positions, velocities=None, start_time: float | None = None) -> None:
        """Execute a joint trajectory: knot ``times`` [s] relative to ``start_time`` (times[0] must be 0, strictly
        increasing), ``positions`` (K, 6) [rad], optional ``velocities`` (K, 6) [rad/s].

        Interpolation is piecewise cubic Hermite through the knots: with the given velocities, else with monotone
        (non-overshooting) PCHIP velocities, the first one equal to the running reference's velocity at
        start_time and the last one zero. ``start_time`` [s] (sim time, default now) must not be in the past. If a
        trajectory is running at start_time, the new one replaces its tail from start_time (preemption) and its
        first point must match the running reference there (position within
        ``RobotParams.start_position_tolerance``, velocity within ``start_velocity_tolerance``); otherwise the first
        point must match the held position (or the measured one) within the position tolerance, at rest.
        The whole interpolated curve is checked (exactly, per segment) against position, velocity and acceleration
        limits. Raises `CommandRejected` and changes nothing if any check fails.
        """
        rp = self.cell.params.robot
        now = self.time
        try:
            k = len(times)
        except TypeError:
            k = 0
        if k > MAX_TRAJECTORY_POINTS:
            raise CommandRejected(f"trajectory: {k} points, more than the {MAX_TRAJECTORY_POINTS} one command may hold "
                                  "(send it in pieces: a start_ns inside the running one continues it)")
        try:
            t = np.asarray(times, dtype=float).reshape(-1)
            P = np.asarray(positions, dtype=float)
        except (TypeError, ValueError) as exc:
            raise CommandRejected(f"trajectory: cannot read times/positions: {exc}") from exc
        if P.ndim != 2 or P.shape[1] != 6 or P.shape[0] != t.shape[0] or t.shape[0] < 2:
            raise CommandRejected(f"trajectory: need K >= 2 times and (K, 6) positions, got times {t.shape}, "
                                  f"positions {P.shape}")
        self._check_finite("trajectory times", t)
        self._check_finite("trajectory positions", P)
        if abs(t[0]) > 1e-9:
            raise CommandRejected(f"trajectory: times[0] must be 0 (relative to start_time), got {t[0]}")
        dtk = np.diff(t)
        if np.any(dtk <= 0):
            k = int(np.argmax(dtk <= 0))
            raise CommandRejected(f"trajectory: non-monotonic times: times[{k + 1}]={t[k + 1]} <= times[{k}]={t[k]}")
        if start_time is None:
            t0 = now
        else:
            t0 = float(start_time)
            if not np.isfinite(t0):
                raise CommandRejected(f"trajectory: non-finite start_time {start_time}")
            if t0 < now - 1e-9:
                raise CommandRejected(f"trajectory: start_time {t0:.4f} s is in the past (now {now:.4f} s)")
        T = t0 + t
        self._check_q_limits("trajectory", P, T)
        running = self._cmd.mode == "trajectory" and self._cmd.traj is not None and t0 < self._cmd.traj.t[-1]
        if running:
            p_ref, v_ref, _ = self._cmd.traj.evaluate(t0)
        else:
            p_ref, v_ref = self._reference(now)
            if self._cmd.mode == "freedrive":
                v_ref = np.zeros(6)
            if t0 > now + 1e-12 and np.any(np.abs(v_ref) > rp.start_velocity_tolerance):
                raise CommandRejected("trajectory: a future start_time needs the robot at rest or a running "
                                      "trajectory to splice into; the servo set point is still moving")
        if velocities is None:
            V = pchip_velocities(t, P, v_ref, np.zeros(6))
        else:
            V = np.asarray(velocities, dtype=float)
            if V.shape != P.shape:
                raise CommandRejected(f"trajectory: velocities shape {V.shape} differs from positions {P.shape}")
            self._check_finite("trajectory velocities", V)
        # first point vs the running/held state
        dp = np.abs(P[0] - p_ref)
        if not running:
            dp = np.minimum(dp, np.abs(P[0] - self.q()))
        if np.any(dp > rp.start_position_tolerance):
            j = int(np.argmax(dp))
            what = "running trajectory" if running else "held position"
            raise CommandRejected(f"trajectory: first point {self.names[j]} = {P[0, j]:.6f} rad differs from the "
                                  f"{what} {p_ref[j]:.6f} rad at t={t0:.4f} s by {dp[j]:.2e} > "
                                  f"{rp.start_position_tolerance:.1e} rad")
        dv = np.abs(V[0] - v_ref)  # v_ref: running trajectory at t0, else the servo set point's velocity (or 0)
        if np.any(dv > rp.start_velocity_tolerance):
            j = int(np.argmax(dv))
            raise CommandRejected(f"trajectory: first point velocity {self.names[j]} = {V[0, j]:.4f} rad/s differs "
                                  f"from the reference {v_ref[j]:.4f} rad/s at t={t0:.4f} s")
        new = HermiteTrajectory(T, P, V)
        bad = limit_violation(new, self.names, self.lower, self.upper, self.vmax, self.amax, t_ref=t0)
        if bad is not None:
            raise CommandRejected(f"trajectory{' (interpolated)' if bad[0] == 'position' else ''}: {bad[1]}")
        # splice: keep the running trajectory up to t0 (or hold until t0), then the new one
        if running:
            old = self._cmd.traj
            keep = old.t < t0 - 1e-12
            kt, kp, kv = old.t[keep], old.p[keep], old.v[keep]
            if len(kt):
                kt, kp, kv = np.append(kt, t0), np.vstack([kp, p_ref]), np.vstack([kv, v_ref])
                # the new first knot replaces the old state at t0 (within tolerance)
                new = HermiteTrajectory(np.concatenate([kt[:-1], T]), np.vstack([kp[:-1], P]),
                                        np.vstack([kv[:-1], V]))
        elif t0 > now + 1e-12:
            new = HermiteTrajectory(np.concatenate([[now], T]), np.vstack([P[0], P]), np.vstack([np.zeros(6), V]))
        self._begin_motion()
        self._cmd = _Command(mode="trajectory", q_hold=P[-1].copy(), traj=new)

    def servo(self, q_target) -> None:
        """Stream a servo target ``q_target`` (6,) [rad]: the set point moves towards it no faster than the joint
        velocity limits and with the acceleration limits (teleoperation). A new target replaces the previous one."""
        q = np.asarray(q_target, dtype=float).reshape(-1)
        if q.shape != (6,):
            raise CommandRejected(f"servo: need 6 joint values, got {q.shape}")
        self._check_finite("servo target", q)
        self._check_q_limits("servo target", q)
        if self._cmd.mode == "servo" and self._cmd.servo is not None:
            self._cmd.servo.target = q.copy()
            self._cmd.q_hold = q.copy()
            return
        p, v = self._reference(self.time)
        if self._cmd.mode == "freedrive":
            v = np.zeros(6)
        self._begin_motion()
        self._cmd = _Command(mode="servo", q_hold=q.copy(), servo=_Servo(target=q.copy(), q=p, v=v))

    def jog(self, twist, frame: str = "tool", dt: float = 0.1) -> None:
        """Cartesian jog (pendant): move the TCP with ``twist`` = (vx, vy, vz [m/s], wx, wy, wz [rad/s]) for ``dt``
        [s], then stop and hold. frame="tool": twist in TCP axes (turning with the tool); "base": in base axes
        (linear part = TCP point velocity).

        Mode "jog": every control step the twist is turned into joint rates with the damped pseudo-inverse of the
        TCP Jacobian (pinocchio) at the current set point, scaled uniformly so that no joint exceeds its velocity
        limit, and integrated, so the TCP moves at the commanded speed along the commanded Cartesian axis. The
        twist ramps in and out within the joint acceleration limits and ``jog_linear_acceleration`` /
        ``jog_angular_acceleration`` (the ramp-out begins at ``dt`` and mirrors the ramp-in, so the TCP travels
        twist * dt). A jog command while jogging replaces the twist and restarts ``dt`` from now without stopping
        in between (pendants stream jog steps); the ramp then blends the old twist into the new one. Refused if
        the twist is too fast or the joint target predicted ``dt`` ahead is outside the joint limits."""
        w = np.asarray(twist, dtype=float).reshape(-1)
        if w.shape != (6,):
            raise CommandRejected(f"jog: twist needs 6 values, got {w.shape}")
        self._check_finite("jog twist", w)
        if frame not in ("tool", "base"):
            raise CommandRejected(f"jog: frame must be 'tool' or 'base', got {frame!r}")
        if not (np.isfinite(dt) and 0 < dt <= 1.0):
            raise CommandRejected(f"jog: dt must be in (0, 1] s, got {dt}")
        if np.linalg.norm(w[:3]) > self.jog_max_linear:
            raise CommandRejected(f"jog: linear speed {np.linalg.norm(w[:3]):.3f} m/s exceeds {self.jog_max_linear} m/s")
        if np.linalg.norm(w[3:]) > self.jog_max_angular:
            raise CommandRejected(f"jog: angular speed {np.linalg.norm(w[3:]):.3f} rad/s exceeds "
                                  f"{self.jog_max_angular} rad/s")
        q0, v0 = self._reference(self.time)
        if self._cmd.mode == "freedrive":
            v0 = np.zeros(6)
        _, qd = self._jog_rates(q0, w, frame)
        self._check_q_limits("jog target", q0 + qd * dt)
        t_end = self.time + float(dt)
        if self._cmd.mode == "jog" and self._cmd.jog is not None:
            jg = self._cmd.jog
            jg.twist, jg.frame, jg.t_end = w.copy(), frame, t_end
            return
        self._begin_motion()
        self._cmd = _Command(mode="jog", q_hold=q0.copy(), jog=_Jog(twist=w.copy(), frame=frame, t_end=t_end,
                                                                    q=q0.copy(), v=v0.copy()))

    def freedrive(self, enabled: bool) -> None:
        """Enable/disable freedrive (kinesthetic teaching): the arm's weight is compensated, the position gains are
        off and only ``RobotParams.freedrive_damping`` resists, so `apply_wrench` (a hand) moves it. Disabling
        holds the current position."""
        m = self.model
        if enabled:
            self._begin_motion()
            self._cmd = _Command(mode="freedrive", q_hold=self.q())
            kd = np.array(self.cell.params.robot.freedrive_damping, dtype=float)
            m.actuator_gainprm[self._act, 0] = 0.0
            m.actuator_biasprm[self._act, 1] = 0.0
            m.actuator_biasprm[self._act, 2] = -kd
        else:
            if self._cmd.mode == "freedrive":
                self._restore_gains()
                self._cmd = _Command(mode="hold", q_hold=self.q())

    def _restore_gains(self) -> None:
        m = self.model
        m.actuator_gainprm[self._act, 0] = self._kp
        m.actuator_biasprm[self._act, 1] = -self._kp
        m.actuator_biasprm[self._act, 2] = -self._kv

    def apply_wrench(self, wrench, frame: str = "base") -> None:
        """Apply an external wrench (fx, fy, fz [N], tx, ty, tz [N m]) at the TCP from now on (zeros removes it);
        frame="base": components in base axes, "tool": in TCP axes (turning with the tool)."""
        w = np.asarray(wrench, dtype=float).reshape(-1)
        if w.shape != (6,):
            raise CommandRejected(f"apply_wrench: need 6 values, got {w.shape}")
        self._check_finite("apply_wrench", w)
        if frame not in ("tool", "base"):
            raise CommandRejected(f"apply_wrench: frame must be 'tool' or 'base', got {frame!r}")
        if np.linalg.norm(w[:3]) > self.max_wrench_force or np.linalg.norm(w[3:]) > self.max_wrench_torque:
            raise CommandRejected(f"apply_wrench: |f| {np.linalg.norm(w[:3]):.1f} N / |t| {np.linalg.norm(w[3:]):.1f} "
                                  f"N m exceed {self.max_wrench_force} N / {self.max_wrench_torque} N m")
        self._wrench, self._wrench_frame = w.copy(), frame
        self._wrench_on = bool(np.any(w))

    def gripper(self, command, force: float | None = None) -> None:
        """Gripper command: "open", "close", or an opening [m] (pad apex to apex) within
        ``GripperParams.opening_range``; ``force`` [N] (0, max_force] limits the finger servo (default
        ``GripperParams.default_force``). The fingers move at ``GripperParams.speed`` and stop on contact."""
        gp = self.cell.params.gripper
        if isinstance(command, str):
            if command == "open":
                target = gp.opening_range[1]
            elif command == "close":
                target = gp.opening_range[0]
            else:
                raise CommandRejected(f"gripper: command must be 'open', 'close' or an opening in m, got {command!r}")
        else:
            try:
                target = float(command)
            except (TypeError, ValueError) as exc:
                raise CommandRejected(f"gripper: cannot read opening {command!r}") from exc
            if not np.isfinite(target):
                raise CommandRejected(f"gripper: non-finite opening {target}")
            if not gp.opening_range[0] <= target <= gp.opening_range[1]:
                raise CommandRejected(f"gripper: opening {target:.4f} m outside [{gp.opening_range[0]}, "
                                      f"{gp.opening_range[1]}] m")
        f = gp.default_force if force is None else float(force)
        if not (np.isfinite(f) and 0 < f <= gp.max_force):
            raise CommandRejected(f"gripper: force {f} N outside (0, {gp.max_force}] N")
        self._grip_target = target / 2.0
        self.model.actuator_forcerange[self._grip_act] = (-f, f)

    def stop(self, reason: str = "stop requested") -> None:
        """Stop: clear any trajectory/servo/freedrive and hold the measured position; records ``reason``."""
        self._halt(reason)

    def next_cycle(self, angle: float | None = None, reload_tray: bool = False) -> float:
        """Start a new polishing cycle: the carrier disk stops at ``angle`` [rad] (default: drawn uniformly in
        [0, 2 pi) from this robot's seeded generator), carrying samples that sit in its holes. With
        ``reload_tray`` every sample not held goes back to its initial place on the tray first (the operator
        unloaded the machine and reloaded the tray). Returns the angle.
        Raises `CommandRejected` for a non-finite angle or one beyond ``MAX_DISK_ANGLE``."""
        if angle is not None:
            try:
                angle = float(angle)
            except (TypeError, ValueError) as exc:
                raise CommandRejected(f"cycle: cannot read angle {angle!r}") from exc
            if not np.isfinite(angle) or abs(angle) > MAX_DISK_ANGLE:
                raise CommandRejected(f"cycle: disk angle {angle} rad outside [-{MAX_DISK_ANGLE:g}, {MAX_DISK_ANGLE:g}] "
                                      "rad (the sim cannot take it safely)")
        a = float(self.rng.uniform(0.0, 2 * np.pi)) if angle is None else angle
        if reload_tray:
            held = self._grasped_index()
            for i, ((qa, da), q0) in enumerate(zip(self._sample_adr, self._sample_qpos0)):
                if i != held:
                    self.data.qpos[qa:qa + 7] = q0
                    self.data.qvel[da:da + 6] = 0.0
        set_disk_angle(self.model, self.data, self.cell, a)
        return a

    # ---------------------------------------------------------------- outputs
    def _sync(self) -> None:
        """Make the derived poses (bodies, sites, cameras) match the current qpos: ``mj_step`` leaves them at the
        start of the last step. Harmless for the simulation (the next step recomputes them)."""
        if self._synced_time != self.data.time:
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_camlight(self.model, self.data)
            self._synced_time = self.data.time

    def joint_state(self) -> JointState:
        """Arm joint state; effort = servo torque + gravity compensation torque [N m]."""
        d = self.data
        eff = d.actuator_force[self._act] + d.qfrc_gravcomp[self._dadr]
        return JointState(header=_header(self.time), name=list(self.names), position=self.q(), velocity=self.qd(),
                          effort=eff.copy())

    def _site_pose(self, sid: int) -> Pose:
        self._sync()
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[sid].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[sid]
        p = pose_from_T(T)
        return Pose(position=p[:3], orientation=p[3:])

    def ee_pose(self) -> EEPose:
        """Flange and TCP poses in the base frame."""
        return EEPose(self.time, self._site_pose(self._flange_site), self._site_pose(self._tcp_site))

    def _grasped_index(self, g1: np.ndarray | None = None, g2: np.ndarray | None = None) -> int:
        """Index of the sample held between both pads, or -1: a sample touched by the left and by the right
        finger/pad geoms, each pushing it towards the other finger (contact normal within 60 deg of the closing
        axis), i.e. squeezed between them. Pads merely resting on a sample's top face do not hold it.
        ``g1``, ``g2``: the active contacts' geoms (default: read from the data)."""
        d = self.data
        n = d.ncon
        if n == 0:
            return -1
        if g1 is None or g2 is None:
            g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        gg = self._grasp_geom
        k = np.flatnonzero(gg[g1] & gg[g2])  # finger/pad against sample (or pad/pad, sample/sample: sorted out below)
        if len(k) < 2:
            return -1  # fewer than two such contacts: no sample is squeezed
        side, sidx = self._pad_side_l, self._sample_index_l
        # (contact, side, sample, sign) for finger/pad vs sample contacts, those with the finger/pad as geom1 first;
        # sign turns the normal (geom1 -> geom2) into the direction from the finger/pad into the sample
        ia, ib, sda, sdb, sma, smb = [], [], [], [], [], []
        for i, a, b in zip(k.tolist(), g1[k].tolist(), g2[k].tolist()):
            if side[a] >= 0 and sidx[b] >= 0:
                ia.append(i), sda.append(side[a]), sma.append(sidx[b])
            elif side[b] >= 0 and sidx[a] >= 0:
                ib.append(i), sdb.append(side[b]), smb.append(sidx[a])
        na, nb = len(ia), len(ib)
        if na + nb < 2:
            return -1
        u = d.xpos[self._finger_bodies[1]] - d.xpos[self._finger_bodies[0]]  # closing axis, left -> right finger
        u = u / max(float(np.linalg.norm(u)), 1e-12)
        push = (d.contact.frame[ia + ib, :3] @ u).tolist()  # > 0: pushes the sample towards the right finger
        left, right = set(), set()
        for j, (sd, smp) in enumerate(zip(sda + sdb, sma + smb)):
            p = push[j] if j < na else -push[j]  # from the finger/pad into the sample
            if (p if sd == 0 else -p) > _GRASP_NORMAL_COS:
                (left if sd == 0 else right).add(smp)
        both = left & right
        return min(both) if both else -1  # the lowest index squeezed from both sides

    def gripper_state(self) -> GripperState:
        """Gripper opening [m], finger force [N], whether (and which) sample is held between both pads."""
        gi = self._grasped_index()
        return GripperState(header=_header(self.time), opening=float(2.0 * self.data.qpos[self._finger_qadr]),
                            force=float(abs(self.data.actuator_force[self._grip_act])), grasped=gi >= 0,
                            object=self.cell.sample_body_names[gi] if gi >= 0 else "")

    def state(self) -> SceneState:
        """Scene state for renderers: the cell's id, full qpos, and names + poses of all movable bodies (base frame).
        A renderer's copy of the model reproduces the scene from it: set ``qpos`` and run ``mj_kinematics``
        followed by ``mj_camlight`` (camera poses are computed there), or ``mj_forward``."""
        self._sync()
        d = self.data
        return SceneState(header=_header(self.time), cell=self.cell.id, qpos=d.qpos.copy(),
                          body_names=list(self._movable_names), positions=d.xpos[self._movable].copy(),
                          orientations=d.xquat[self._movable].copy())

    def sample_poses(self) -> np.ndarray:
        """Ground truth (evaluation only): the samples' poses (n, 7) (``truth().sample_poses``, without the
        contacts)."""
        self._sync()
        d = self.data
        return np.concatenate([d.xpos[self._sample_bodies], d.xquat[self._sample_bodies]], axis=1)

    def truth(self) -> GroundTruth:
        """Ground truth (evaluation only): sample and hole poses, disk angle, all active contacts with forces."""
        sp = self.sample_poses()
        d, m = self.data, self.model
        hp = np.empty((len(self._hole_sites), 7))
        for i, sid in enumerate(self._hole_sites):
            T = np.eye(4)
            T[:3, :3] = d.site_xmat[sid].reshape(3, 3)
            T[:3, 3] = d.site_xpos[sid]
            hp[i] = pose_from_T(T)
        f6 = np.zeros(6)
        contacts = []
        name = lambda o, i: mujoco.mj_id2name(m, o, int(i))  # noqa: E731
        for i in range(d.ncon):
            c = d.contact[i]
            mujoco.mj_contactForce(m, d, i, f6)
            contacts.append(ContactInfo(name(mujoco.mjtObj.mjOBJ_GEOM, c.geom1), name(mujoco.mjtObj.mjOBJ_GEOM, c.geom2),
                                        name(mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[c.geom1]),
                                        name(mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[c.geom2]),
                                        float(c.dist), float(f6[0]), c.pos.copy()))
        return GroundTruth(self.time, self.cell.sample_body_names, sp, self.cell.hole_site_names, hp,
                           disk_angle_of(m, d, self.cell), tuple(contacts))

    @property
    def stopped(self) -> bool:
        """Whether the robot is stopped (``status().stopped``, without building the message)."""
        return self._cmd.mode == "stopped"

    @property
    def mode(self) -> str:
        """``status().mode``, without building the message."""
        return self._cmd.mode

    @property
    def reason(self) -> str:
        """``status().reason``: the last stop reason."""
        return self._reason

    def status(self) -> RobotStatus:
        """Mode, whether stopped, and the last stop reason (the node adds what it knows of commands)."""
        return RobotStatus(header=_header(self.time, ""), mode=self._cmd.mode, stopped=self._cmd.mode == "stopped",
                           reason=self._reason)

    def warnings(self) -> dict[str, int]:
        """MuJoCo warning counters that are non-zero (empty dict: no warnings)."""
        return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(self.data.warning)
                if i < int(mujoco.mjtWarning.mjNWARNING) and w.number > 0}
