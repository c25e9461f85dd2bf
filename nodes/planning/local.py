"""Local replanning of the running path's tail (paper IV.D, Fig. 5).

When the hole estimate first arrives (the robot at x_observ, sim time t_observ), the new final goal (a TCP pose) is
turned into a joint goal x_goal_final by IK seeded with the old goal. x_start_loc is the running trajectory's state
``lookahead_s`` later (the robot keeps following the global path meanwhile, the dotted line of Fig. 5). The search
is restricted to the ball of centre O = (x_start_loc + x_goal_final) / 2 and radius
r = ||x_start_loc - x_goal_final|| (joint space, or the weighted joint metric if weights are given) minus the
obstacles: the bounds are the ball's box and the validity test rejects every state outside the ball before any
collision check.

Direct tails first (``LocalParams.direct``), each only if it stays in its ball, is near-optimal (at most
``direct_max_ratio`` times the straight distance) and passes the fine re-check: the *shifted* running tail
(`shifted_tail`: the running trajectory with its own timing plus a smootherstep offset onto the new goal; no search
and no time parameterisation; it bends only the running trajectory's last few tenths of a second when the limits
allow, so x_start_loc comes later on the running path and the ball is smaller, `shift_starts`), then the straight
joint segment timed from the running velocity (from the same later x_start_loc first). When they are blocked,
Fig. 5's search from ``lookahead_s`` after x_observ: a quick RRT-Connect inside the ball checks that start and goal
connect there; if not, the ball is widened (``widen_factor``, ``widen_steps`` times) and then the global planner
takes over (a fallback, counted). Then RRT* runs in the ball. The tail is
time-parameterised from the running velocity at x_start_loc, its executed curve re-checked at fine resolution
(`PlanningScene.check_trajectory`), and spliced there: position and velocity continuous (the sim's preemption).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from ompl import util as ou

from nodes.planning.plan import JointSpaceProblem, PlannerParams, plan_between
from nodes.planning.scene import PlanningScene, joint_length
from nodes.planning.timing import TimedPath, TimingParams, check_limits, concatenate, time_parameterize
from schemas.geometry import inv_T
from sim.motion import HermiteTrajectory


@dataclass(frozen=True)
class LocalParams:
    """lookahead_s: x_start_loc is this far [s] ahead of x_observ on the running trajectory (longer than the
    replanning takes). widen_factor / widen_steps: ball widening when start and goal do not connect in it.
    connect_checks: collision-check budget of the connectivity test; rrtstar: the local RRT* settings (joint
    space: unit weights). fallback: use the global planner when the (widened) ball does not connect.
    replan_threshold: replan again when the goal TCP moves more than this [m]. ik_tolerance: accepted IK position
    error [m]. verify_resolution: fine re-check step [m] of arm motion (see `PlanningScene.densify`).
    splice_knot_spacings: spline knot spacings [rad] tried for the tail timed from the running velocity (coarse, so the
    turn from the running direction is gentle; the result is re-checked). recheck_replans: when no tail passes the
    re-check, search again this many times with 4x finer motion checks. deformed_tail: when the searched path
    cannot be executed from the running velocity, try the running tail bent smoothly onto the new goal (tangent at
    x_start_loc, inside the ball, re-checked) before searching again. end_margin_s: x_start_loc stays at least this
    far [s] before the running trajectory's end, so the tail splices into it (the sim takes a future start only
    inside a running trajectory, or from rest).
    direct: direct tails tried inside the ball before any search, in order (the search runs when all are
    blocked): "shifted" (`shifted_tail`: the running tail with its timing, moved smoothly onto the new goal),
    "straight" (the straight joint segment, timed from the running velocity). direct_max_ratio: a direct tail
    is used only if its length in the ball's metric is at most this times the straight distance (near-optimal).
    shift_knot_dt: largest knot spacing [s] of the shifted tail. shift_share / shift_min_window_s: the shifted tail
    first bends only the running trajectory's last T seconds, T the shortest time (at least
    ``shift_min_window_s`` [s]) in which the bend adds at most ``shift_share`` of the velocity and acceleration
    limits (x_start_loc later than ``lookahead_s`` after x_observ: the robot follows the verified global path
    longer, Fig. 5's dotted line; a smaller ball, a shorter tail to re-check); when that breaks the limits or is
    blocked, 2T, 4T, ... and last from ``lookahead_s`` after x_observ (`shift_starts`). 0.5 (it was 0.25): a
    shorter bend, so about 30 % fewer states to re-check (`pbd bench replan`: the same success, seam velocity jump
    0); the running trajectory decelerates to rest there, and the tail's limits are checked exactly either way."""

    lookahead_s: float = 0.1
    end_margin_s: float = 0.02
    widen_factor: float = 1.5
    widen_steps: int = 2
    connect_checks: int = 200
    rrtstar: PlannerParams = PlannerParams(planner="rrtstar", check_budget=150, time_budget_s=0.05, range=0.0,
                                           goal_bias=0.3, resolution=0.02, weights=(1.0,) * 6,
                                           simplify=True, simplify_steps=10, stop_ratio=0.001)
    fallback: PlannerParams = PlannerParams(planner="rrtconnect", check_budget=3000, time_budget_s=0.5)
    fallback_enabled: bool = True
    replan_threshold: float = 0.002
    ik_tolerance: float = 1e-4
    verify_resolution: float = 0.005
    splice_knot_spacings: tuple[float, ...] = (0.3, 1.0, 0.1, 0.03)
    recheck_replans: int = 1
    deformed_tail: bool = True
    direct: tuple[str, ...] = ("shifted", "straight")
    direct_max_ratio: float = 1.5
    shift_knot_dt: float = 0.05
    shift_share: float = 0.5
    shift_min_window_s: float = 0.1


@dataclass
class LocalResult:
    """success / reason; t_start [s] (sim time of x_start_loc), q_start_loc, q_goal (6,) [rad]; ball (centre,
    radius) [rad]; path (K, 6) from x_start_loc to the goal; tail: its time parameterisation (times relative to
    t_start); fallback: the global planner was used; plan_s: wall time of IK + connectivity + RRT* + re-check,
    total_s: plus the time parameterisation [s] (figures only); info: counts (checks, widenings, samples outside
    the ball, collision checks outside the ball)."""

    success: bool
    reason: str = ""
    t_start: float = 0.0
    q_start_loc: np.ndarray = field(default_factory=lambda: np.zeros(6))
    v_start_loc: np.ndarray = field(default_factory=lambda: np.zeros(6))
    q_goal: np.ndarray = field(default_factory=lambda: np.zeros(6))
    ball: tuple = (None, 0.0)
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    tail: TimedPath | None = None
    fallback: bool = False
    plan_s: float = 0.0
    total_s: float = 0.0
    info: dict = field(default_factory=dict)


def goal_from_hole(T_base_hole_old: np.ndarray, T_base_hole_new: np.ndarray, T_base_tcp_goal_old: np.ndarray,
                   symmetric: bool = True) -> np.ndarray:
    """The new TCP goal: the old goal moved rigidly with the hole (``T_new @ inv(T_old) @ T_goal_old``); with
    ``symmetric`` (a round sample in a round hole: the turn about the hole axis does not matter) only translated
    by the hole's displacement, keeping the old goal's orientation."""
    if not symmetric:
        return T_base_hole_new @ inv_T(T_base_hole_old) @ T_base_tcp_goal_old
    T = np.array(T_base_tcp_goal_old, dtype=float)
    T[:3, 3] += T_base_hole_new[:3, 3] - T_base_hole_old[:3, 3]
    return T


class LocalReplanner:
    """Fig. 5 on a `PlanningScene` (its attachment: what the robot holds on the tail)."""

    def __init__(self, scene: PlanningScene, params: LocalParams = LocalParams(),
                 timing: TimingParams = TimingParams(velocity_scale=1.0, acceleration_scale=1.0,
                                                     gridpoints_per_rad=30.0, min_gridpoints=20)):
        self.scene, self.params, self.timing = scene, params, timing
        self.last_goal_tcp: np.ndarray | None = None
        self.verify_checks = 0  # collision checks of the fine re-checks (all calls)

    def needs_replan(self, T_goal_tcp: np.ndarray) -> bool:
        """True for the first goal and whenever the goal TCP moved more than ``replan_threshold`` since the last
        successful replan."""
        if self.last_goal_tcp is None:
            return True
        return float(np.linalg.norm(T_goal_tcp[:3, 3] - self.last_goal_tcp[:3, 3])) > self.params.replan_threshold

    def replan(self, running: HermiteTrajectory, t_observ: float, T_goal_tcp: np.ndarray, q_goal_old: np.ndarray,
               seed: int = 0) -> LocalResult:
        """Replan the tail of ``running`` (absolute sim times [s]) towards ``T_goal_tcp`` (4x4, base frame)."""
        w0 = time.perf_counter()
        p, sc = self.params, self.scene
        t_end = float(running.t[-1])
        # on the running trajectory (it may be a tail that starts later than the observation)
        t_loc = min(max(float(t_observ) + p.lookahead_s, float(running.t[0])), t_end - p.end_margin_s)
        if t_loc < float(t_observ):  # seen too late: no time left inside the running trajectory to splice
            q_end, v_end, _ = running.evaluate(t_end)
            res = LocalResult(False, t_start=t_end, q_start_loc=q_end, v_start_loc=v_end)
            res.reason = (f"hole seen {t_end - float(t_observ):.3f} s before the running trajectory ends: less than "
                          f"end_margin_s ({p.end_margin_s} s) left to splice a tail into it")
            return self._done(res, w0)
        q_loc, v_loc, _ = running.evaluate(t_loc)
        res = LocalResult(False, t_start=t_loc, q_start_loc=q_loc, v_start_loc=v_loc)
        ik = sc.kin.ik(T_goal_tcp, q_goal_old)
        if not ik.success or ik.position_error > p.ik_tolerance:
            res.reason = (f"goal pose unreachable: IK from the old goal ends {ik.position_error * 1e3:.2f} mm / "
                          f"{np.degrees(ik.rotation_error):.2f} deg away")
            return self._done(res, w0)
        q_goal = ik.q
        res.q_goal = q_goal
        if not sc.valid(q_goal):
            res.reason = sc.describe_invalid(q_goal, "goal state invalid")
            return self._done(res, w0)
        info = {"widenings": 0, "checks": 0, "outside_ball": 0, "rrtstar": "", "replans": 0, "searches": [],
                "balls": []}
        w = np.asarray(p.rrtstar.weights if p.rrtstar.weights is not None else np.ones(6), dtype=float)
        res.ball = ((q_loc + q_goal) / 2, float(np.linalg.norm((q_loc - q_goal) * w)))  # Fig. 5's ball
        if not self._direct(running, t_loc, q_goal, w, res, info):
            if not self._search_tail(running, t_loc, q_loc, v_loc, q_goal, seed, res, info, w0):
                res.info = info
                return self._done(res, w0)
        res.success = True
        res.info = info
        self.last_goal_tcp = np.array(T_goal_tcp, dtype=float)
        return self._done(res, w0)

    def _search_tail(self, running: HermiteTrajectory, t_loc: float, q_loc: np.ndarray, v_loc: np.ndarray,
                     q_goal: np.ndarray, seed: int, res: LocalResult, info: dict, w0: float) -> bool:
        """Fig. 5's ball search (`_ball_plan`), the tail timed from the running velocity and re-checked; failing
        that, the deformed running tail, a finer search, and last the stop-and-go tail from the old goal. Sets
        res.path / res.tail, or res.reason and returns False."""
        p = self.params
        try_straight = "straight" not in p.direct  # else tried (and blocked) as a direct tail
        rp = p.rrtstar
        why = ""
        for attempt in range(p.recheck_replans + 1):
            path = self._ball_plan(q_loc, q_goal, seed + attempt, res, info, rp, try_straight)
            if path is None:
                return False
            if attempt == 0:
                res.plan_s = time.perf_counter() - w0
            tail, why = self._time_and_check(path, v_loc, q_goal)
            if tail is not None:
                res.path, res.tail = path, tail
                break
            if attempt == 0 and p.deformed_tail:
                bent = deformed_tail(running, t_loc, q_goal)
                c, r = res.ball
                if np.all(np.linalg.norm(bent - c, axis=1) <= r * (1 + 1e-9)):
                    tail, why_b = self._time_and_check(bent, v_loc, q_goal, (0.1, 0.3))
                    if tail is not None:
                        res.path, res.tail = bent, tail
                        info["rrtstar"] += "; its path not executable at speed: the deformed running tail used"
                        break
                    why += f"; deformed tail: {why_b}"
            info["replans"] += 1
            rp = dataclasses.replace(rp, resolution=rp.resolution / 4)  # finer motion checks, then again
        if res.tail is None:
            # no checked speed profile from the running velocity along a new path (it cannot stop in time,
            # turns too sharply at speed, or the spline leaves the checked corridor): follow the running
            # trajectory to its end, then go to the new goal from rest
            info["timing_fallback"] = why
            keep = running.t > t_loc + 1e-9
            old = TimedPath(np.concatenate([[0.0], running.t[keep] - t_loc]), np.vstack([q_loc, running.p[keep]]),
                            np.vstack([v_loc, running.v[keep]]))
            path2 = self._ball_plan(running.p[-1], q_goal, seed + 99, res, info, dataclasses.replace(
                p.rrtstar, resolution=p.rrtstar.resolution / 4))
            last, why2 = ((None, "no path from the old goal") if path2 is None
                          else self._time_and_check(path2, None, q_goal))
            if last is None:
                res.reason = f"no checked tail: {why}; from the old goal: {why2}"
                return False
            res.tail = concatenate([old, last])
            res.path = np.vstack([old.positions, path2[1:]])
        return True

    def _time_and_check(self, path: np.ndarray, v_start: np.ndarray | None, q_goal: np.ndarray,
                        spacings: tuple[float, ...] | None = None) -> tuple[TimedPath | None, str]:
        """The first of the spline spacings whose time parameterisation (from ``v_start``) passes the fine
        re-check, or (None, why not). ``path`` starts on the running trajectory (where the robot goes anyway)
        and ``q_goal`` is the checked goal (`_check_states`)."""
        q_start = path[0]
        p, sc = self.params, self.scene
        vmax, amax = sc.cell.joint_velocity_limit, sc.cell.joint_acceleration_limit
        why = ""
        if spacings is None:
            spacings = p.splice_knot_spacings if v_start is not None else (self.timing.knot_spacing,)
        for spacing in spacings:
            # a coarse spline (few knots) turns gently from the running direction onto the new path; a fine one
            # stays closer to the checked polyline
            try:
                tail = time_parameterize(path, vmax, amax, dataclasses.replace(self.timing, knot_spacing=spacing),
                                         v_start=v_start)
            except ValueError as exc:
                why = f"time parameterisation: {exc}"
                continue
            ok, why_c, _ = self._check_states(sc.densify_trajectory(tail.hermite(), p.verify_resolution), q_start,
                                              q_goal, "fine re-check of the trajectory")
            if ok:
                return tail, ""
            why = f"time-parameterised tail failed the fine re-check: {why_c}"
        return None, why

    def _direct(self, running: HermiteTrajectory, t_loc: float, q_goal: np.ndarray, w: np.ndarray, res: LocalResult,
                info: dict) -> bool:
        """The direct tails of ``params.direct`` in order (module docstring): the first that stays in its Fig. 5
        ball, is at most ``direct_max_ratio`` times that ball's straight distance long (weights ``w``), keeps the
        limits and passes the fine re-check becomes res.tail (True; it may start later than ``t_loc``, the
        shortest bend `shift_starts` allows first: res.t_start, q_start_loc, v_start_loc and ball follow it);
        False when every one is blocked."""
        p, sc = self.params, self.scene
        vmax, amax = sc.cell.joint_velocity_limit, sc.cell.joint_acceleration_limit
        t_end = float(running.t[-1])
        starts = shift_starts(running, t_loc, q_goal, vmax, amax, p.shift_share, p.shift_min_window_s)
        for kind in p.direct:
            if kind == "shifted":
                for t_b in starts:
                    why = self._try_shifted(running, t_b, q_goal, w, res, info)
                    if not why:
                        return True
                    info["searches"].append(f"shifted tail from {t_b - t_loc:.3f} s after x_start_loc blocked: {why}")
            elif kind == "straight":
                for t_b in sorted({starts[0], t_loc}, reverse=True):  # the shortest bend first, as above
                    why = self._try_straight(running, t_b, q_goal, w, res, info)
                    if not why:
                        return True
                    info["searches"].append(f"straight tail from {t_b - t_loc:.3f} s after x_start_loc blocked: "
                                            f"{why}")
            else:
                raise ValueError(f"unknown direct tail {kind!r}; choose from ('shifted', 'straight')")
        return False

    def _try_straight(self, running: HermiteTrajectory, t_b: float, q_goal: np.ndarray, w: np.ndarray,
                      res: LocalResult, info: dict) -> str:
        """The straight joint segment from the running state at ``t_b`` to ``q_goal``, timed from the running
        velocity there: "" and res filled when it passes (its ball, the fine re-check), else why not."""
        q_b, v_b, _ = running.evaluate(t_b)
        c, r = (q_b + q_goal) / 2, float(np.linalg.norm((q_b - q_goal) * w))
        path = np.vstack([q_b, q_goal])
        tail, why = self._time_and_check(path, v_b, q_goal, self.params.splice_knot_spacings[:1])
        if tail is None:
            return why
        if not np.all(np.linalg.norm((tail.positions - c) * w, axis=1) <= r * (1 + 1e-9)):
            return "its spline leaves the ball"
        res.t_start, res.q_start_loc, res.v_start_loc, res.ball = float(t_b), q_b, v_b, (c, r)
        res.path, res.tail = path, tail
        info["rrtstar"] = "skipped: straight segment free"
        info["searches"].append(info["rrtstar"])
        return ""

    def _try_shifted(self, running: HermiteTrajectory, t_b: float, q_goal: np.ndarray, w: np.ndarray,
                     res: LocalResult, info: dict) -> str:
        """`shifted_tail` from ``t_b``: "" and res filled when it passes (limits, length, ball, fine re-check),
        else why not."""
        p, sc = self.params, self.scene
        tail = shifted_tail(running, t_b, q_goal, p.shift_knot_dt)
        if tail is None:
            return "the running trajectory does not end at rest"
        vmax, amax = sc.cell.joint_velocity_limit, sc.cell.joint_acceleration_limit
        if not within_limits(tail, vmax, amax):
            return check_limits(tail, vmax, amax)  # the sentence saying which limit (the same verdict)
        q_b = tail.positions[0]
        c, r = (q_b + q_goal) / 2, float(np.linalg.norm((q_b - q_goal) * w))
        length = joint_length(tail.positions, w)
        if length > p.direct_max_ratio * r + 1e-12:
            return f"{length / r:.2f} times the straight distance"
        D = sc.densify_trajectory(tail.hermite(), p.verify_resolution)
        if not np.all(np.linalg.norm((D - c) * w, axis=1) <= r * (1 + 1e-9)):
            return "leaves its ball"
        ok, why, n = self._check_states(D, q_b, q_goal, "fine re-check of the shifted tail")
        if not ok:
            return why
        res.t_start, res.q_start_loc, res.v_start_loc = float(t_b), q_b, tail.velocities[0]
        res.ball = (c, r)
        res.path, res.tail = tail.positions, tail
        info["rrtstar"] = "skipped: shifted running tail free"
        info["searches"].append(info["rrtstar"])
        info["checked_states"] = n
        return ""

    def _check_states(self, D: np.ndarray, q_start: np.ndarray, q_goal: np.ndarray, what: str
                      ) -> tuple[bool, str, int]:
        """The fine re-check of a tail's densified states ``D`` (N, 6). Its first state is not re-checked when
        it is ``q_start``, the running trajectory's state at the splice (the robot gets there whatever the
        replan does), nor its last when it is ``q_goal`` (checked exactly by `replan` already); both compared
        bit for bit. Returns (ok, why, states checked); counts them into ``verify_checks``."""
        sc = self.scene
        D = D[int(len(D) > 0 and np.array_equal(D[0], q_start)):]
        D = D[:len(D) - int(len(D) > 0 and np.array_equal(D[-1], q_goal))]
        if not len(D):
            return True, "", 0
        c0 = sc.checks
        ok, why = sc.check_states(D, what)
        self.verify_checks += sc.checks - c0
        return ok, why, len(D)

    def _ball_plan(self, q_loc: np.ndarray, q_goal: np.ndarray, seed: int, res: LocalResult, info: dict,
                   rp: PlannerParams, try_straight: bool = True) -> np.ndarray | None:
        """Fig. 5's search from q_loc to q_goal with the RRT* settings ``rp`` (first the straight segment, if
        ``try_straight``): the path or None (then res.reason says why); sets res.ball and res.fallback, counts
        into ``info``."""
        p, sc = self.params, self.scene
        ou.RNG.setSeed(int(seed) + 1)
        w = np.asarray(rp.weights if rp.weights is not None else np.ones(6), dtype=float)
        centre = (q_loc + q_goal) / 2
        r = float(np.linalg.norm((q_loc - q_goal) * w))
        info["rrtstar"] = "run"
        if r < 1e-9:
            return np.vstack([q_loc, q_goal])
        path = None
        for step in range(p.widen_steps + 1):
            ball = (centre, r * p.widen_factor ** step)
            if res.ball[0] is None:
                res.ball = ball
            info["balls"].append((ball[0].copy(), float(ball[1])))
            prob = JointSpaceProblem(sc, q_loc, q_goal, dataclasses.replace(rp, planner="rrtconnect"), ball=ball)
            c0 = sc.checks
            straight = try_straight and prob.si.checkMotion(prob.state(q_loc), prob.state(q_goal))  # exact
            info["checks"] += sc.checks - c0
            if straight:  # start and goal connect by the straight segment: the optimum of the ball's metric
                info["rrtstar"] = "skipped: straight segment free"
                info["searches"].append(info["rrtstar"])
                path = np.vstack([q_loc, q_goal])
                break
            con = prob.solve(check_budget=p.connect_checks, simplify=True)
            info["checks"] += con.checks
            info["outside_ball"] += prob.outside_ball
            if not con.success:
                info["widenings"] += 1
                info["searches"].append("no connection in the ball")
                continue
            star = JointSpaceProblem(sc, q_loc, q_goal, rp, ball=ball)
            sres = star.solve()
            info["checks"] += sres.checks
            info["outside_ball"] += star.outside_ball
            path = con.path
            if not sres.success:
                info["rrtstar"] = f"no path in budget ({sres.reason}); RRT-Connect path used"
            elif sres.joint_length <= con.joint_length:
                path = sres.path
            else:
                info["rrtstar"] = "the shortcut RRT-Connect path is shorter; used"
            info["searches"].append(info["rrtstar"])
            break
        if path is None:
            if not p.fallback_enabled:
                res.reason = f"start and goal do not connect in the ball (widened {p.widen_steps} times)"
                return None
            res.fallback = True
            info["searches"].append("global fallback")
            g = plan_between(sc, q_loc, q_goal, p.fallback, seed=seed, verify=False)
            info["checks"] += g.checks
            if not g.success:
                res.reason = f"fallback global planner: {g.reason}"
                return None
            path = g.path
        return path

    def _done(self, res: LocalResult, w0: float) -> LocalResult:
        res.total_s = time.perf_counter() - w0
        if not res.plan_s:
            res.plan_s = res.total_s
        return res


def deformed_tail(running: HermiteTrajectory, t_start: float, q_goal: np.ndarray) -> np.ndarray:
    """The running trajectory's knots after ``t_start`` (from its state there), shifted by
    ``a(u) * (q_goal - old goal)`` with the smoothstep ``a(u) = 3u^2 - 2u^3`` of the normalised arc length ``u``:
    the same start and start direction, ending at ``q_goal``."""
    q0, _, _ = running.evaluate(t_start)
    P = np.vstack([q0, running.p[running.t > t_start + 1e-9]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    u = s / s[-1] if s[-1] > 0 else np.ones(len(s))
    a = 3 * u**2 - 2 * u**3
    out = P + a[:, None] * (np.asarray(q_goal) - P[-1])
    out[0], out[-1] = q0, q_goal
    return out


def shifted_tail(running: HermiteTrajectory, t_start: float, q_goal: np.ndarray, knot_dt: float = 0.01
                 ) -> TimedPath | None:
    """The running trajectory after ``t_start`` with its own timing, plus the offset ``s(u) (q_goal - old goal)``
    where ``s(u) = 10u^3 - 15u^4 + 6u^5`` of the normalised time ``u`` (0 at ``t_start``, 1 at the end): it starts
    with the running state (position, velocity and acceleration: s, s' and s'' are 0 at u = 0) and ends at rest on
    ``q_goal``. Knots: equally spaced, at most ``knot_dt`` [s] apart (their cubic Hermite is what runs and what
    the caller checks); times relative to ``t_start``. None if
    the running trajectory does not end at rest (or ``t_start`` is not before its end)."""
    t_end = float(running.t[-1])
    T = t_end - float(t_start)
    if T <= 0 or np.any(np.abs(running.v[-1]) > 1e-9):
        return None
    t = np.linspace(float(t_start), t_end, max(2, int(np.ceil(T / knot_dt)) + 1))
    P, V, _ = running.sample(t)
    q0, v0, _ = running.evaluate(t_start)
    u = (t - t_start) / T
    d = np.asarray(q_goal, dtype=float) - running.p[-1]
    P = P + (u**3 * (10 - 15 * u + 6 * u**2))[:, None] * d
    V = V + (30 * u**2 * (1 - u) ** 2 / T)[:, None] * d
    P[0], V[0] = q0, v0
    P[-1], V[-1] = q_goal, 0.0
    return TimedPath(t - t_start, P, V)


def shift_starts(running: HermiteTrajectory, t_loc: float, q_goal: np.ndarray, vmax: np.ndarray, amax: np.ndarray,
                 share: float = 0.25, min_window_s: float = 0.1) -> list[float]:
    """Start times [s] to try for `shifted_tail`, latest first: ``t_end - T``, ``t_end - 2T``, ... and ``t_loc``
    (none before it), where T is the shortest window (at least ``min_window_s``) in which the offset
    ``d = q_goal - old goal`` of the smootherstep adds at most ``share`` of the limits: its peak velocity
    ``1.875 |d_j| / T`` <= share * vmax_j and peak acceleration ``5.774 |d_j| / T^2`` <= share * amax_j."""
    t_end = float(running.t[-1])
    d = np.abs(np.asarray(q_goal, dtype=float) - running.p[-1])
    T = max(min_window_s, float(np.max(1.875 * d / (share * vmax))),
            float(np.sqrt(np.max(10 / np.sqrt(3) * d / (share * amax)))))
    out = []
    while t_end - T > t_loc:
        out.append(t_end - T)
        T *= 2
    return out + [t_loc]


def within_limits(tp: TimedPath, vmax: np.ndarray, amax: np.ndarray) -> bool:
    """True if the cubic Hermite of ``tp`` keeps the velocity and acceleration limits ``vmax`` [rad/s], ``amax``
    [rad/s^2] (6,) everywhere: the verdict of `check_limits` without position limits (`sim.motion.limit_violation`,
    the same extremes and tolerance), computed with only what that verdict needs (no position extremes, no
    sentence): acceleration is linear on a segment (extremes at its ends), velocity quadratic (its ends and the
    vertex)."""
    h, _, a1, a2, a3 = tp.hermite().coefficients()
    acc0, acc1 = 2 * a2, 2 * a2 + 6 * a3 * h
    if np.any(np.maximum(np.abs(acc0), np.abs(acc1)) > np.asarray(amax) * (1 + 1e-9) + 1e-12):
        return False
    with np.errstate(divide="ignore", invalid="ignore"):
        sv = np.where(np.abs(a3) > 1e-15, -a2 / (3 * a3), 0.0)
    sv = np.where((sv > 0) & (sv < h), sv, 0.0)
    hh = h + 0 * a1
    vabs = np.maximum(np.maximum(np.abs(a1), np.abs(a1 + 2 * a2 * hh + 3 * a3 * hh**2)),
                      np.abs(a1 + 2 * a2 * sv + 3 * a3 * sv**2))
    return not np.any(vabs > np.asarray(vmax) * (1 + 1e-9) + 1e-12)


def splice(running: HermiteTrajectory, res: LocalResult) -> HermiteTrajectory:
    """The running trajectory up to ``res.t_start`` followed by the new tail, as the sim's preemption builds it."""
    keep = running.t < res.t_start - 1e-12
    tail = res.tail
    return HermiteTrajectory(np.concatenate([running.t[keep], tail.times + res.t_start]),
                             np.vstack([running.p[keep], tail.positions]),
                             np.vstack([running.v[keep], tail.velocities]))
