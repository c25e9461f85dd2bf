"""Synthetic operators who demonstrate the peg-in-hole task as people do, not as a planner would.

An `OperatorModel` (a `Subject` with its habits, a teaching method and a seed) turns the task geometry of a cell
(`TaskGeometry`: where the sample stands, which hole it goes to) into the *intended* tool path over time
(`IntendedPath`): minimum-jerk reaches between via points with a sideways detour and an overshoot that is then
corrected, hesitations (pauses with only tremor), corrective sub-movements of shrinking size near the goal (more of
them in teleoperation, where the safety distance spoils the view), and physiological tremor (8-12 Hz, sub-mm). The
path is the TCP's (base frame, tool pointing down, with small yaw wobble) and carries the gripper events (close at
the grasp, open at the release). For the pendant the operator instead produces jog steps, one Cartesian axis at a
time (`pendant_jogs`).

Time is relative to the start of the demonstration [s]; every draw comes from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import make_T, rot_z

R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool pointing down; TCP y (closing axis) along base -y at zero yaw
METHODS = ("kinesthetic", "teleoperation", "pendant")


@dataclass(frozen=True)
class Subject:
    """One operator's habits.

    name; speed: how fast they move (1 = typical; reach durations scale with 1/speed) [1];
    detour: sideways detour of a long reach, as a fraction of its length [1]; overshoot: overshoot past a via
    point as a fraction of the reach [1]; tremor: physiological tremor amplitude (RMS per axis) [m];
    tremor_hz: its peak frequency [Hz]; hesitation: mean pause before a fine move [s]; corrections: mean number
    of corrective sub-movements at the goal in kinesthetic teaching [1]; precision: the std of the first
    placement error at the goal [m]; reaction: pendant button reaction time [s].
    """

    name: str
    speed: float = 1.0
    detour: float = 0.08
    overshoot: float = 0.04
    tremor: float = 0.0003
    tremor_hz: float = 10.0
    hesitation: float = 0.8
    corrections: float = 3.0
    precision: float = 0.004
    reaction: float = 0.35


SUBJECTS = (
    Subject("s1_steady", speed=1.0, detour=0.06, overshoot=0.03, tremor=0.00025, tremor_hz=9.0, hesitation=0.6,
            corrections=3.0, precision=0.003, reaction=0.30),
    Subject("s2_fast", speed=1.35, detour=0.10, overshoot=0.07, tremor=0.00035, tremor_hz=11.0, hesitation=0.4,
            corrections=4.0, precision=0.005, reaction=0.25),
    Subject("s3_cautious", speed=0.75, detour=0.05, overshoot=0.02, tremor=0.0002, tremor_hz=8.5, hesitation=1.3,
            corrections=3.0, precision=0.002, reaction=0.45),
    Subject("s4_shaky", speed=1.0, detour=0.09, overshoot=0.05, tremor=0.0006, tremor_hz=10.5, hesitation=0.9,
            corrections=4.0, precision=0.005, reaction=0.35),
    Subject("s5_wanderer", speed=0.9, detour=0.16, overshoot=0.05, tremor=0.0003, tremor_hz=9.5, hesitation=0.8,
            corrections=3.5, precision=0.004, reaction=0.40),
)

# how the method changes the habits: reach duration, the transport's detour and overshoot, corrective
# sub-movements over the hole (corrections) and with the sample in it (insert_corrections: its rim guides it, so as
# many as by hand), hesitation, first-placement error, and how far above the task's release pose [m] they let go
_METHOD_FACTORS = {
    "kinesthetic": dict(duration=1.0, detour=1.0, overshoot=1.0, corrections=1.0, insert_corrections=1.0,
                        hesitation=1.0, precision=1.0),
    # teleoperated, from the safety distance: slower, wider and overshooting reaches (depth is hard to judge from
    # there), more corrections over the hole, and no feel for the disk: they release the sample 3 mm higher (the
    # pads clear of the disk by 5 mm, the sample still deep in the hole)
    "teleoperation": dict(duration=2.1, detour=1.8, overshoot=1.3, corrections=1.8, insert_corrections=1.0,
                          hesitation=1.8, precision=2.0, release_clearance=0.003),
    "pendant": dict(duration=1.0, detour=0.0, overshoot=1.0, corrections=1.0, insert_corrections=1.0,
                    hesitation=1.0, precision=1.0),
}


@dataclass(frozen=True)
class TaskGeometry:
    """The task in the base frame [m]: TCP start, grasp TCP pose (T_base_tcp at the grasp), release TCP pose
    (sample in the hole, its bottom ``release_height`` above the platen), transport height of the TCP, the sample
    and hole names, the hole's pose, the sample's height [m], the tool yaw [rad] at the grasp (the start's) and at
    the release (T_base_tcp = make_T(R_DOWN @ rot_z(yaw), p)), the via point [m] outside the splash guard
    (at transport height) from which the tool descends over the hole without meeting the machine's head, and the
    machine's centre (x, y) [m] (a transport's detour bends away from it: people do not swing into the machine)."""

    T_start: np.ndarray
    T_grasp: np.ndarray
    T_release: np.ndarray
    transport_z: float
    sample: str
    hole: str
    hole_T: np.ndarray
    sample_height: float
    yaw: float = 0.0
    yaw_release: float = 0.0
    via_hole: np.ndarray | None = None
    machine_xy: np.ndarray | None = None

    @staticmethod
    def from_cell(cell, sample: int = 4, hole: int | None = None, release_height: float = 0.004,
                  clearance: float = 0.035) -> "TaskGeometry":
        """Task of ``cell``: tray sample ``sample`` into hole ``hole`` (default: the hole nearest the robot, the
        one an operator reaches first); the transport height keeps the sample's bottom ``clearance`` [m] above the
        machine's splash guard."""
        from sim.kinematics import Kinematics

        kin = Kinematics(cell)
        T_start = kin.T_base_tcp(np.array(cell.params.robot.home_q))
        h = float(cell.sample_heights[sample])
        xy = cell.sample_xy[sample]
        plate = cell.params.tray.plate_size[2]
        z_grasp = plate + h - min(0.012, h - 0.0165)  # pads' centre 12 mm below the top (as the sim's grasp test)
        below = z_grasp - plate  # TCP above the sample's bottom
        holes = cell.hole_poses()
        mp = cell.params.machine
        c = np.array(mp.center_xy)
        if hole is None:  # the hole farthest from the machine head's arm (its footprint on the disk): easiest reach
            rel = holes[:, :2, 3] - c
            dx = np.maximum(-mp.head_overhang - rel[:, 0], 0.0)
            dy = np.maximum(np.abs(rel[:, 1]) - mp.head_arm_width / 2, 0.0)
            hole = int(np.argmax(np.hypot(dx, dy) - 1e-3 * np.linalg.norm(holes[:, :2, 3] - xy, axis=1)))
        H = holes[hole]
        # the sample's bottom release_height above the platen, the pads kept 2 mm above the disk's top face
        z_release = max(cell.platen_top_z + release_height + below,
                        cell.disk_top_z + cell.params.gripper.pad_height / 2 + 0.002)
        guard_top = cell.disk_top_z + cell.params.machine.guard_height_above_disk
        transport_z = guard_top + clearance + below
        # grasp at the start's yaw about the vertical (the samples are round); at the hole the operator turns the
        # tool so the camera (TCP +x) faces away from the disk centre and the head
        R0 = T_start[:3, :3]
        yaw = float(np.arctan2(-R0[1, 0], R0[0, 0]))  # R0 = R_DOWN rot_z(yaw): TCP x = (cos yaw, -sin yaw, 0)
        u = H[:2, 3] - c
        yaw_h = float(np.arctan2(-u[1], u[0]))
        yaw_h = yaw + float(np.angle(np.exp(1j * (yaw_h - yaw))))
        # come in from outside the splash guard, below the head: transport height until then
        via = np.array([*(H[:2, 3] + u / np.linalg.norm(u) * (mp.guard_radius + 0.05 - mp.hole_ring_radius)),
                        transport_z])
        return TaskGeometry(T_start=T_start, T_grasp=make_T(R_DOWN @ rot_z(yaw), (xy[0], xy[1], z_grasp)),
                            yaw=yaw, yaw_release=yaw_h, via_hole=via, machine_xy=c.copy(),
                            T_release=make_T(R_DOWN @ rot_z(yaw_h), H[:3, 3] + np.array([0, 0, z_release - H[2, 3]])),
                            transport_z=float(transport_z), sample=cell.sample_body_names[sample],
                            hole=cell.hole_site_names[hole], hole_T=H, sample_height=h)


@dataclass
class IntendedPath:
    """What the operator means to do: times t (m,) [s], TCP positions p (m, 3) [m] and yaw (m,) [rad] about the
    downward tool axis (T_base_tcp = make_T(R_DOWN @ rot_z(yaw), p)), gripper events [(time s, "open"|"close")],
    and the grasp and release times [s]."""

    t: np.ndarray
    p: np.ndarray
    yaw: np.ndarray
    events: list
    t_grasp: float
    t_release: float

    def T(self, i: int) -> np.ndarray:
        """T_base_tcp at sample ``i``."""
        return make_T(R_DOWN @ rot_z(float(self.yaw[i])), self.p[i])

    def at(self, time: float) -> tuple[np.ndarray, float]:
        """(position (3,), yaw) interpolated at ``time`` [s] (clamped)."""
        p = np.array([np.interp(time, self.t, self.p[:, k]) for k in range(3)])
        return p, float(np.interp(time, self.t, self.yaw))


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


class OperatorModel:
    """A subject teaching with ``method`` ("kinesthetic" | "teleoperation" | "pendant"), seeded.

    rate: sampling rate of the intended path [Hz] (the tracker's 240 Hz)."""

    def __init__(self, subject: Subject, method: str, seed: int = 0, rate: float = 240.0):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if not rate > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate}")
        self.subject, self.method, self.rate = subject, method, float(rate)
        self.f = _METHOD_FACTORS[method]
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ pieces of movement
    def _reach_time(self, dist: float) -> float:
        """Fitts-like duration [s] of a reach over ``dist`` [m]."""
        base = 0.45 + 1.6 * np.log2(1.0 + dist / 0.02) * 0.42
        return float(base * self.f["duration"] / self.subject.speed * self.rng.uniform(0.85, 1.15))

    def _segment(self, p0, p1, duration, detour: float, overshoot: float, away=None):
        """Positions of a reach p0 -> p1 over ``duration`` [s]: min-jerk along the line, a sideways (horizontal,
        else vertical) bump of ``detour`` x length (to a random side, or away from the point ``away`` (x, y) [m]),
        overshooting by ``overshoot`` x length and returning."""
        n = max(2, int(round(duration * self.rate)))
        s = np.arange(1, n + 1) / n
        d = p1 - p0
        L = float(np.linalg.norm(d))
        if L < 1e-9:
            return np.repeat(p1[None], n, axis=0)
        u = d / L
        side = np.cross(u, [0.0, 0.0, 1.0])
        if np.linalg.norm(side) < 0.3:
            side = np.cross(u, [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        b = min_jerk(s)
        # overshoot: the profile goes to 1 + o and back (o decays in the last quarter)
        o = overshoot * np.exp(-((s - 0.8) / 0.12) ** 2) * (s > 0.5)
        sign = self.rng.choice([-1.0, 1.0])
        if away is not None:
            sign = 1.0 if float(np.dot(side[:2], 0.5 * (p0 + p1)[:2] - np.asarray(away, float)[:2])) >= 0 else -1.0
        bump = detour * L * np.sin(np.pi * b) * sign
        return p0 + np.outer(b + o, d) + np.outer(bump, side)

    def _tremor(self, n: int) -> np.ndarray:
        """(n, 3) physiological tremor: two narrow-band components around ``tremor_hz`` per axis, RMS ``tremor``."""
        t = np.arange(n) / self.rate
        out = np.zeros((n, 3))
        for _ in range(2):
            f = self.subject.tremor_hz * self.rng.uniform(0.92, 1.08, 3)
            ph = self.rng.uniform(0, 2 * np.pi, 3)
            out += np.sin(2 * np.pi * t[:, None] * f + ph)
        return out * self.subject.tremor  # sum of two unit sines has RMS 1

    def _pause(self, p, mean: float):
        n = max(1, int(round(self.rng.gamma(2.0, mean / 2.0) * self.rate)))
        return np.repeat(np.asarray(p, float)[None], n, axis=0)

    # ------------------------------------------------------------------ the demonstration
    def intended_path(self, task: TaskGeometry) -> IntendedPath:
        """The intended TCP path of the whole demonstration: start -> above the sample -> down -> grasp -> lift ->
        transport -> above the hole -> fine alignment (corrective sub-movements, hesitations) -> insertion ->
        release -> retreat."""
        if self.method == "pendant":
            raise ValueError("the pendant operator jogs: use pendant_jogs")
        sj, f, rng = self.subject, self.f, self.rng
        hes = sj.hesitation * f["hesitation"]
        g, r = task.T_grasp[:3, 3], task.T_release[:3, 3] + np.array([0.0, 0.0, f.get("release_clearance", 0.0)])
        above_g = np.array([g[0], g[1], task.transport_z])
        above_h = task.via_hole
        pre_h = np.array([r[0], r[1], r[2] + 0.035])
        parts = [task.T_start[:3, 3][None]]
        cur = parts[0][-1]
        events, marks = [], {}

        def reach(p1, detour=0.0, overshoot=0.0, dur=None, away=None):
            nonlocal cur
            p1 = np.asarray(p1, float)
            seg = self._segment(cur, p1, dur or self._reach_time(float(np.linalg.norm(p1 - cur))), detour, overshoot,
                                away)
            parts.append(seg)
            cur = seg[-1]

        def pause(mean):
            parts.append(self._pause(cur, mean))

        def wary(e, goal):
            """a placement error ``e`` near the machine with its part towards the machine's centre (its head)
            limited to 2 mm: they err on the open side, away from what the arm could hit"""
            if task.machine_xy is None:
                return e
            u = np.asarray(task.machine_xy, float) - goal[:2]
            u /= max(float(np.linalg.norm(u)), 1e-9)
            a = float(np.dot(e[:2], u))
            return e - np.concatenate([u * (a - 0.002), [0.0]]) if a > 0.002 else e

        def fine(goal, err0, lateral=1.0, near_machine=False, factor="corrections"):
            """corrective sub-movements towards ``goal``, each leaving a smaller error, with hesitations; a
            ``lateral`` of 0 keeps them vertical (the sample is in the hole: its rim allows no sideways move);
            ``factor``: the method's factor on the subject's number of corrections."""
            k = 1 + rng.poisson(max(sj.corrections * f[factor] - 1.0, 0.0))
            for i in range(k):
                e = rng.normal(0, err0 * 0.55**i, 3) * np.array([lateral, lateral, 0.4])
                e = wary(e, goal) if near_machine else e
                pause(hes * 0.6)
                reach(goal + e, dur=self._reach_time(float(np.linalg.norm(goal + e - cur))) * 0.6)
            pause(hes * 0.5)
            reach(goal, dur=0.5 * self.f["duration"] / sj.speed)  # the last, small, settling adjustment

        def now():
            return (sum(len(x) for x in parts) - 1) / self.rate

        reach(above_g + rng.normal(0, 0.01, 3), detour=sj.detour * f["detour"] * 0.5, overshoot=sj.overshoot)
        pause(hes * 0.4)
        reach(g + np.array([0, 0, 0.01]))
        fine(g, sj.precision * f["precision"] * 0.4)
        pause(0.3)
        marks["grasp"] = now()
        events.append((now(), "close"))
        pause(0.9)  # the gripper closes
        reach(above_g + np.array([0, 0, 0.01]) + rng.normal(0, 0.01, 3))
        marks["transport"] = now()
        reach(above_h + rng.normal(0, 0.012, 3), detour=sj.detour * f["detour"],
              overshoot=sj.overshoot * f["overshoot"], away=task.machine_xy)
        marks["transported"] = now()
        pause(hes)
        reach(pre_h + wary(rng.normal(0, sj.precision * f["precision"], 3), pre_h))
        fine(pre_h, sj.precision * f["precision"], near_machine=True)
        pause(hes * 0.5)
        reach(r + np.array([0, 0, 0.004]), dur=1.6 * f["duration"] / sj.speed)
        fine(r, sj.precision * f["precision"] * 0.25, lateral=0.0, factor="insert_corrections")
        pause(0.3)
        marks["release"] = now()
        events.append((now(), "open"))
        pause(0.8)
        reach(pre_h + np.array([0, 0, 0.04]))
        pause(0.3)
        p = np.concatenate(parts)
        p = p + self._tremor(len(p))
        t = np.arange(len(p)) / self.rate
        yaw = np.cumsum(rng.normal(0, 0.002, len(p)))
        turn = min_jerk((t - marks["transport"]) / max(marks["transported"] - marks["transport"], 1e-6))
        yaw = task.yaw + turn * (task.yaw_release - task.yaw) \
            + 0.03 * np.tanh((yaw - np.linspace(0, yaw[-1], len(p))) / 0.03)  # wobble < 2 deg
        return IntendedPath(t=t, p=p, yaw=yaw, events=events, t_grasp=marks["grasp"], t_release=marks["release"])

    # ------------------------------------------------------------------ pendant
    def pendant(self, task: TaskGeometry, **kw) -> "PendantOperator":
        """The closed-loop pendant operator of this subject for ``task`` (see `PendantOperator`)."""
        if self.method != "pendant":
            raise ValueError("pendant() is for the pendant method")
        return PendantOperator(self.subject, task, self.rng, **kw)


class OperatorEyes:
    """The teleoperating operator's visual loop (they watch the robot from the safety distance and correct by hand).

    ``look(t, tcp, sample)`` at demonstration time ``t`` [s] with what is in view now: the tool point ``tcp`` (3,) [m]
    and the held sample's centre ``sample`` (3,) [m] (None: not known). What they act on is what they saw
    ``delay`` [s] ago: before the grasp the tool, after it the sample's axis (its x, y with the tool's z: they put
    the sample, not the tool, over the hole). Every ``period`` [s], while the intended point at that time is within
    ``zone`` [m] of the grasp or the release and the release is not yet done, they move their whole hand by
    ``gain`` [1/s] x ``period`` x (intended - seen), the sum limited to ``limit`` [m] per axis; once the intended
    tool is over the hole, less than ``insert_depth`` [m] above the release, they correct only its height. Returns the
    correction (3,) [m, base axes] when it changed, else None. All times are the operator's (from the start of the
    demonstration); nothing here reads a clock."""

    def __init__(self, ip: IntendedPath, task: TaskGeometry, gain: float = 1.5, delay: float = 0.25,
                 period: float = 0.1, zone: float = 0.06, limit: float = 0.02, insert_depth: float = 0.015):
        self.insert_depth = float(insert_depth)
        if not (gain >= 0 and delay >= 0 and period > 0 and zone >= 0 and limit >= 0):
            raise ValueError("OperatorEyes: gain, delay, zone, limit must be >= 0 and period > 0")
        self.ip, self.gain, self.delay, self.period, self.zone, self.limit = ip, gain, delay, period, zone, limit
        self.goals = (task.T_grasp[:3, 3].copy(), task.T_release[:3, 3].copy())
        self.corr = np.zeros(3)
        self._seen: list = []
        self.t_next = 0.0

    def look(self, t: float, tcp, sample=None) -> np.ndarray | None:
        if t < self.t_next - 1e-9:
            return None
        self.t_next = t + self.period
        ip = self.ip
        p = np.asarray(tcp, float).copy()
        if sample is not None and t >= ip.t_grasp:
            p[:2] = np.asarray(sample, float)[:2]
        self._seen.append((t, p))
        t_seen = t - self.delay
        if self._seen[0][0] > t_seen or t >= ip.t_release:
            return None
        while len(self._seen) > 1 and self._seen[1][0] <= t_seen:
            self._seen.pop(0)
        p_int, _ = ip.at(t_seen)
        if min(np.linalg.norm(p_int - g) for g in self.goals) >= self.zone:
            return None
        err = p_int - self._seen[0][1]
        r = self.goals[1]
        if t_seen >= ip.t_grasp and p_int[2] < r[2] + self.insert_depth and np.hypot(*(p_int[:2] - r[:2])) < 0.01:
            err[:2] = 0.0  # lowering the sample into the hole: its rim guides it, sideways pushes would jam it
        self.corr = np.clip(self.corr + self.gain * self.period * err, -self.limit, self.limit)
        return self.corr.copy()


class PendantOperator:
    """A subject at the teach pendant: jogs the TCP one Cartesian (base) axis at a time to each via point (up to the
    transport height, over the sample, down, close; up, over the hole, down to the pre-insertion height, down into
    the hole, open; up), looking at where the tool actually is before every press.

    Far from the goal on an axis they hold the jog button at the fastest pendant speed (``speeds`` [m/s]) the
    remaining distance allows and let go after a reaction time (so they over- or undershoot); within
    ``fine_zone`` [m] they use incremental steps (``steps`` [m], moved at the slowest speed). Switching to another
    axis costs a pause. `decide(t, p)` is called at sim time t [s] (>= ``t_next``) with the TCP position p [m] and
    returns a command or None: ("jog", axis, signed speed [m/s] (axis 5: about base z [rad/s]), duration [s]), ("gripper", "close" | "open"), or
    ("done",). Marks the grasp and release times in ``t_grasp`` / ``t_release``."""

    def __init__(self, subject: Subject, task: TaskGeometry, rng, speeds=(0.25, 0.05, 0.01),
                 steps=(0.005, 0.001, 0.0002), fine_zone: float = 0.012, tolerance: float = 0.0005,
                 acceleration: float = 1.0):
        self.sj, self.rng = subject, rng
        self.speeds, self.steps = speeds, steps
        self.fine_zone, self.tol, self.acc = fine_zone, tolerance, acceleration
        g, r, s = task.T_grasp[:3, 3], task.T_release[:3, 3], task.T_start[:3, 3]
        zt = task.transport_z
        v = task.via_hole
        self.plan = [np.array([s[0], s[1], zt]), np.array([g[0], g[1], zt]), g + [0, 0, 0.02], g, "close",
                     np.array([g[0], g[1], zt]), np.array([v[0], g[1], zt]), v.copy(), ("yaw", task.yaw_release),
                     np.array([r[0], r[1], v[2]]), r + [0, 0, 0.03], r, "open", r + [0, 0, 0.06]]
        self.k, self.axis, self.t_next = 0, None, 0.0
        self.t_grasp = self.t_release = None
        self._pending = None

    def decide(self, t: float, p, yaw: float = 0.0) -> tuple | None:
        sj, rng = self.sj, self.rng
        if self._pending is not None:
            cmd, self._pending = self._pending, None
            if cmd == "close":
                self.t_grasp = t
            else:
                self.t_release = t
            self.t_next = t + 1.2  # watch the gripper move
            return ("gripper", cmd)
        while self.k < len(self.plan):
            item = self.plan[self.k]
            if isinstance(item, tuple):  # turn the tool about the vertical: rotation jog about base z
                d = float(np.angle(np.exp(1j * (item[1] - yaw))))
                if abs(d) < np.radians(1.0):
                    self.k += 1
                    self.axis = None
                    continue
                if self.axis != 5:
                    self.axis = 5
                    self.t_next = t + 0.8 + sj.hesitation
                    return None
                w = 0.5 if abs(d) > 0.1 else 0.05
                hold = float(np.clip(abs(d) / w + rng.normal(0.0, sj.reaction * 0.3), 0.05, 1.0))
                self.t_next = t + hold + w / 5.0 + sj.reaction + rng.gamma(2.0, sj.hesitation / 2.5)
                return ("jog", 5, float(-np.sign(d) * w), hold)  # about base z: the yaw turns the other way
            if isinstance(item, str):
                self.k += 1
                self._pending = item
                self.t_next = t + sj.hesitation + rng.uniform(0.5, 1.5)  # find the gripper button
                return None
            rem = item - np.asarray(p, float)
            todo = np.abs(rem) > self.tol
            if not todo.any():
                self.k += 1
                self.axis = None
                continue
            if self.axis is None or not todo[self.axis]:
                self.axis = int(np.argmax(np.where(todo, np.abs(rem), -1.0)))
                self.t_next = t + 0.8 + sj.hesitation  # switch the pendant to this axis, look at the tool
                return None
            a = self.axis
            d = float(rem[a])
            if abs(d) > self.fine_zone:
                v = next((v for v in self.speeds if abs(d) > v * 0.6), self.speeds[-1])
                hold = abs(d) / v + rng.normal(0.0, sj.reaction * 0.3)  # released late or early
                hold = float(np.clip(hold, 0.05, 1.0))
            else:
                step = next((s for s in self.steps if abs(d) >= s * 0.8), self.steps[-1])
                v, hold = self.speeds[-1], min(step / self.speeds[-1], 1.0)
            self.t_next = t + hold + v / self.acc + sj.reaction + rng.gamma(2.0, sj.hesitation / 2.5)
            return ("jog", a, float(np.sign(d) * v), float(hold))
        return ("done",)
