"""Sampling-based planning between two joint states through OMPL (paper IV.C, Algorithm 2).

The search space is the UR5's 6-D joint space, scaled per joint by a weight ``w_j`` [m/rad] (the TCP's lever arm
about that joint at the problem's middle configuration, floored for the gripper and sample around the tool axis):
OMPL plans in ``y = w * q``, so its Euclidean path length (the cost all planners minimise) approximates how far the
arm's end moves [m], a sensible proxy of Table I's TCP path length, which is reported separately (forward
kinematics). Bounds: the joint limits intersected with the box around the start, goal and (optionally) the
demonstrated path, widened by ``bounds_margin`` [rad]: the demonstration always lies inside, so a solution exists.

Planners (``PlannerParams.planner``): "rrtstar" (the paper's RRT*; radius-based rewiring: OMPL's
``r = rewire_factor * gamma* (log n / n)^(1/d)``, the form of the paper's ``gamma (log n / n)^(1/(d+1))`` with
OMPL's exponent), "rrtconnect" (RRT-Connect then shortcutting, the paper's ref. [10]), "informed_rrtstar",
"bitstar", "aorrtc". Collision checking is lazy where the planner allows it (RRT*: delayed checks of candidate
parents, sorted by cost); motions are checked at ``resolution`` [m] (in the scaled metric), end state first.
Every path is then shortcut (``simplify``) and re-checked by the caller at fine resolution.

Budgets: ``check_budget`` collision checks (deterministic for a seed, `ompl.util.RNG.setSeed`) and a wall-clock
``time_budget_s`` cap (the only wall-clock use, so that an unreachable goal can never hang). Optimising planners
stop early when the cost reaches ``(1 + stop_ratio)`` times the straight-line lower bound.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from nodes.planning.scene import PlanningScene, joint_length, lever_arms

ou.noOutputHandler()  # OMPL's console logging off: failures are reported in the results

PLANNERS = ("rrtstar", "rrtconnect", "informed_rrtstar", "bitstar", "aorrtc")


@dataclass(frozen=True)
class PlannerParams:
    """Settings of one planning query.

    planner: one of PLANNERS.
    check_budget: at most this many collision checks (deterministic budget) [count].
    time_budget_s: wall-clock cap [s] (safety net; a run that hits it is not reproducible).
    range: longest tree edge [m] in the scaled metric (0: OMPL's default, 20 % of the space's extent).
    rewire_factor: RRT*/BIT* rewiring radius factor over the asymptotic-optimality bound (1 = gamma*).
    goal_bias: probability of sampling the goal (RRT*).
    resolution: motion check step [m] in the scaled metric while planning.
    simplify: shortcut the solution (OMPL's PathSimplifier: vertex reduction, shortcuts, collapse).
    simplify_time_s: wall-clock cap of the simplification [s].
    simplify_steps: if > 0, a quick simplification instead: this many vertex-reduction and shortcut attempts.
    bounds_margin: margin [rad] around the start/goal/demonstration box of the search space.
    weight_floor: smallest joint weight [m/rad]. weights: fixed joint weights [m/rad] (None: lever arms).
    stop_ratio: optimising planners stop once cost <= (1 + stop_ratio) * straight-line distance.
    approach_lift: when the search finds no path, it is repeated between the states this far [m] above its end
        points (base vertical; 0: off), each joined to its end point by the straight vertical TCP line where that
        is valid: an end point in a recess (the sample just over a hole, below the splash guard's rim) is hard to
        hit by sampling, the state above it is not. The repeated search has its own ``check_budget`` (off by
        default: the budget would no longer bound the query).
    """

    planner: str = "rrtstar"
    check_budget: int = 6000
    time_budget_s: float = 5.0
    range: float = 0.25
    rewire_factor: float = 1.1
    goal_bias: float = 0.05
    resolution: float = 0.015
    simplify: bool = True
    simplify_time_s: float = 0.5
    simplify_steps: int = 0
    bounds_margin: float = 0.6
    weight_floor: float = 0.08
    weights: tuple[float, ...] | None = None
    stop_ratio: float = 0.001
    approach_lift: float = 0.0

    def __post_init__(self):
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}; choose one of {PLANNERS}")
        if self.check_budget < 1 or self.time_budget_s <= 0 or self.resolution <= 0:
            raise ValueError("check_budget, time_budget_s and resolution must be > 0")


@dataclass
class PlanResult:
    """Outcome of a query. path (K, 6) [rad] (empty on failure), from exactly the start to exactly the goal;
    reason: why it failed ("" on success); joint_length [rad], cost (scaled metric) [m], tcp_length [m];
    planning_time_s [s] (wall clock, for figures only); checks: collision checks used."""

    success: bool
    path: np.ndarray
    reason: str = ""
    planner: str = ""
    planning_time_s: float = 0.0
    joint_length: float = 0.0
    cost: float = 0.0
    tcp_length: float = 0.0
    checks: int = 0
    info: dict = field(default_factory=dict)


class _Budget:
    """Termination: collision-check budget or wall-clock cap, whichever comes first."""

    def __init__(self, scene: PlanningScene, checks: int, seconds: float):
        self.scene, self.c0, self.checks = scene, scene.checks, checks
        self.deadline = time.perf_counter() + seconds

    def __call__(self) -> bool:
        return self.scene.checks - self.c0 >= self.checks or time.perf_counter() > self.deadline


def _make_planner(name: str, si: ob.SpaceInformation, p: PlannerParams) -> ob.Planner:
    if name in ("rrtstar", "informed_rrtstar"):
        pl = og.RRTstar(si) if name == "rrtstar" else og.InformedRRTstar(si)
        pl.setKNearest(False)
        pl.setRewireFactor(p.rewire_factor)
        pl.setGoalBias(p.goal_bias)
        pl.setDelayCC(True)
        if p.range > 0:
            pl.setRange(p.range)
        return pl
    if name == "rrtconnect":
        pl = og.RRTConnect(si)
        if p.range > 0:
            pl.setRange(p.range)
        return pl
    if name == "bitstar":
        pl = og.BITstar(si)
        pl.setRewireFactor(p.rewire_factor)
        pl.setSamplesPerBatch(100)
        return pl
    pl = og.AORRTC(si)
    if p.range > 0:
        pl.setRange(p.range)
    return pl


class JointSpaceProblem:
    """One OMPL problem in the scaled joint space of ``scene``; ``ball`` = (centre (6,) [rad], radius [rad] in the
    scaled metric) restricts every state the planner may keep to that ball (the validity test rejects anything
    outside before any collision check; the bounds are the ball's box)."""

    def __init__(self, scene: PlanningScene, q_start: np.ndarray, q_goal: np.ndarray, params: PlannerParams,
                 extra_states: np.ndarray | None = None, ball: tuple[np.ndarray, float] | None = None):
        self.scene, self.params = scene, params
        self.q_start = np.asarray(q_start, dtype=float).copy()
        self.q_goal = np.asarray(q_goal, dtype=float).copy()
        if params.weights is not None:
            w = np.asarray(params.weights, dtype=float)
        else:
            w = lever_arms(scene.kin, (self.q_start + self.q_goal) / 2, params.weight_floor)
        self.w = w
        if ball is not None:
            c, r = np.asarray(ball[0], dtype=float), float(ball[1])
            lo, hi = c - r / w, c + r / w
            self.ball_y = (c * w, r)
        else:
            pts = np.vstack([self.q_start, self.q_goal] + ([] if extra_states is None else [extra_states]))
            lo, hi = pts.min(0) - params.bounds_margin, pts.max(0) + params.bounds_margin
            self.ball_y = None
        lo, hi = np.maximum(lo, scene.lower), np.minimum(hi, scene.upper)
        self.lo, self.hi = lo, hi
        space = ob.RealVectorStateSpace(6)
        b = ob.RealVectorBounds(6)
        for j in range(6):
            b.setLow(j, float(lo[j] * w[j]))
            b.setHigh(j, float(hi[j] * w[j]))
        space.setBounds(b)
        self.space = space
        si = ob.SpaceInformation(space)
        si.setStateValidityChecker(self._valid)
        si.setStateValidityCheckingResolution(params.resolution / space.getMaximumExtent())
        si.setup()
        self.si = si
        self.outside_ball = 0   # states the planner proposed outside the ball (rejected, never collision checked)
        self.checked_outside_ball = 0  # must stay 0: collision checks outside the ball

    # ------------------------------------------------------------------ conversions
    def to_q(self, s) -> np.ndarray:
        return np.array([s[0], s[1], s[2], s[3], s[4], s[5]]) / self.w

    def state(self, q: np.ndarray):
        s = self.si.allocState()
        y = np.asarray(q, dtype=float) * self.w
        for j in range(6):
            s[j] = float(y[j])
        return s

    def in_ball(self, q: np.ndarray) -> bool:
        if self.ball_y is None:
            return True
        c, r = self.ball_y
        return float(np.linalg.norm(q * self.w - c)) <= r * (1 + 1e-12)

    def _valid(self, s) -> bool:
        q = self.to_q(s)
        if self.ball_y is not None and not self.in_ball(q):
            self.outside_ball += 1
            return False
        return self.scene.valid(q, check_limits=False)  # the space's bounds lie within the joint limits

    # ------------------------------------------------------------------ solving
    def solve(self, planner: str | None = None, check_budget: int | None = None,
              time_budget_s: float | None = None, simplify: bool | None = None) -> PlanResult:
        """Plan from q_start to q_goal; returns the raw planner path, shortcut if ``simplify``, with the start and
        goal written back bit for bit."""
        p = self.params
        name = planner or p.planner
        simplify = p.simplify if simplify is None else simplify
        t0 = time.perf_counter()
        c0 = self.scene.checks
        res = PlanResult(False, np.zeros((0, 6)), planner=name)
        for what, q in (("start", self.q_start), ("goal", self.q_goal)):
            if q.shape != (6,) or not np.all(np.isfinite(q)) or not self.scene.in_limits(q):
                res.reason = self.scene.describe_invalid(q, f"{what} state invalid")
                return self._finish(res, t0, c0)
            if not self.in_ball(q):
                res.reason = f"{what} state outside the search ball"
                return self._finish(res, t0, c0)
        self.scene.planning_clearance(True)
        try:
            for what, q in (("start", self.q_start), ("goal", self.q_goal)):
                if not self._valid(self.state(q)):
                    self.scene.planning_clearance(False)  # an end point within the clearance: search without it
                    res.info["clearance"] = f"off ({what} within the planning clearance)"
                    if not self._valid(self.state(q)):
                        res.reason = self.scene.describe_invalid(q, f"{what} state invalid")
                        return self._finish(res, t0, c0)
            return self._search(res, name, simplify, t0, c0, check_budget, time_budget_s)
        finally:
            self.scene.planning_clearance(False)

    def _search(self, res: PlanResult, name: str, simplify: bool, t0: float, c0: int, check_budget: int | None,
                time_budget_s: float | None) -> PlanResult:
        p = self.params
        pdef = ob.ProblemDefinition(self.si)
        pdef.setStartAndGoalStates(self.state(self.q_start), self.state(self.q_goal))
        obj = ob.PathLengthOptimizationObjective(self.si)
        straight = float(np.linalg.norm((self.q_goal - self.q_start) * self.w))
        obj.setCostThreshold(ob.Cost(straight * (1 + p.stop_ratio)))
        pdef.setOptimizationObjective(obj)
        pl = _make_planner(name, self.si, p)
        pl.setProblemDefinition(pdef)
        pl.setup()
        budget = _Budget(self.scene, check_budget or p.check_budget, time_budget_s or p.time_budget_s)
        status = pl.solve(ob.PlannerTerminationCondition(budget))
        exact = pdef.hasExactSolution() if hasattr(pdef, "hasExactSolution") else \
            status.getStatus() == ob.PlannerStatus.EXACT_SOLUTION
        if not exact:
            res.reason = (f"{name}: no path within the budget ({self.scene.checks - c0} collision checks, "
                          f"{time.perf_counter() - t0:.2f} s): {status.asString()}")
            return self._finish(res, t0, c0)
        path = pdef.getSolutionPath()
        res.info["raw_states"] = path.getStateCount()
        if simplify:
            ps = og.PathSimplifier(self.si, pdef.getGoal(), obj)
            if p.simplify_steps > 0:
                ps.reduceVertices(path, p.simplify_steps)
                ps.partialShortcutPath(path, p.simplify_steps)
                ps.reduceVertices(path, p.simplify_steps)
            else:
                ps.simplify(path, ob.timedPlannerTerminationCondition(p.simplify_time_s), True)
        Q = np.array([self.to_q(s) for s in path.getStates()])
        Q[0], Q[-1] = self.q_start, self.q_goal
        res.success, res.path = True, Q
        return self._finish(res, t0, c0)

    def _finish(self, res: PlanResult, t0: float, c0: int) -> PlanResult:
        res.planning_time_s = time.perf_counter() - t0
        res.checks = self.scene.checks - c0
        if res.success:
            res.joint_length = joint_length(res.path)
            res.cost = joint_length(res.path, self.w)
        return res


def plan_between(scene: PlanningScene, q_start: np.ndarray, q_goal: np.ndarray, params: PlannerParams,
                 seed: int = 0, extra_states: np.ndarray | None = None, verify: bool = True,
                 retries: int = 2) -> PlanResult:
    """Plan a collision-free path ``q_start`` -> ``q_goal`` [rad] with ``params.planner`` (seeded), shortcut it,
    and (``verify``) re-check it at the scene's fine resolution: a path that fails is not returned; the query is
    repeated (up to ``retries`` times) with a 3x finer motion-check resolution first."""
    ou.RNG.setSeed(int(seed) + 1)
    t0, checks, why = time.perf_counter(), 0, ""
    p = params
    for attempt in range(retries + 1):
        prob = JointSpaceProblem(scene, q_start, q_goal, p, extra_states=extra_states)
        res = prob.solve()
        checks += res.checks
        if not res.success and p.approach_lift > 0:
            lifted = _lifted_search(scene, np.asarray(q_start, float), np.asarray(q_goal, float), p, extra_states)
            if lifted is not None:
                checks += lifted.checks
                if lifted.success:
                    lifted.info["lifted_after"] = res.reason
                    res = lifted
        if not res.success:
            res.checks, res.planning_time_s = checks, time.perf_counter() - t0
            return res
        ok, why = scene.check_path(res.path) if verify else (True, "")
        if ok:
            res.tcp_length = scene.tcp_length(res.path)
            res.checks, res.planning_time_s = checks, time.perf_counter() - t0
            res.info["attempts"] = attempt + 1
            return res
        p = dataclasses.replace(p, resolution=p.resolution / 3)
    return PlanResult(False, np.zeros((0, 6)), reason=f"{params.planner}: path failed the fine re-check "
                      f"{retries + 1} times; last: {why}", planner=params.planner,
                      planning_time_s=time.perf_counter() - t0, checks=checks)


def _vertical_leg(scene: PlanningScene, q: np.ndarray, lift: float) -> np.ndarray | None:
    """Joint states of the straight vertical TCP line from ``q`` up by ``lift`` [m] (from exactly ``q``), if the
    IK follows it and it passes the fine re-check, else None."""
    from nodes.planning.tcp_shortcut import straight_tcp_segment

    T = scene.kin.T_base_tcp(q)
    T[2, 3] += lift
    r = scene.kin.ik(T, q, max_iterations=100)
    if not r.success or not scene.in_limits(r.q):
        return None
    leg = straight_tcp_segment(scene, q, r.q)
    if leg is None or not scene.check_path(leg)[0]:
        return None
    return leg


def _lifted_search(scene: PlanningScene, q_start: np.ndarray, q_goal: np.ndarray, p: PlannerParams,
                   extra_states: np.ndarray | None) -> PlanResult | None:
    """The search between the states ``approach_lift`` above the end points (those whose vertical leg is valid),
    the legs appended: a path from exactly q_start to exactly q_goal, or None (no leg valid)."""
    up_s = _vertical_leg(scene, q_start, p.approach_lift)
    up_g = _vertical_leg(scene, q_goal, p.approach_lift)
    if up_s is None and up_g is None:
        return None
    a = q_start if up_s is None else up_s[-1]
    b = q_goal if up_g is None else up_g[-1]
    extra = np.vstack([x for x in (extra_states, up_s, up_g) if x is not None])
    res = JointSpaceProblem(scene, a, b, p, extra_states=extra).solve()
    if res.success:
        parts = ([] if up_s is None else [up_s[:-1]]) + [res.path] + ([] if up_g is None else [up_g[::-1][1:]])
        res.path = np.vstack(parts)
        res.path[0], res.path[-1] = q_start, q_goal
        res.joint_length = joint_length(res.path)
        res.info["lifted"] = [up_s is not None, up_g is not None]
    return res
