"""Benchmarks of the planners (`pbd bench plan`, `pbd bench replan`): plain functions returning JSON-able dicts.

bench_plan: N synthetic sub-optimal demonstrations (`nodes.planning.demos`) optimised by every planner; per planner
the means of demo_len_m / opt_len_m / reduction_pct (Table I's TCP path length), gap_to_best_pct (to the shortest
path any planner found with ``best_factor`` x the budget), plan_s_p50, exec_time_s (toppra) and collision_free
(fraction of results whose planned parts pass an independent fine re-check through `CollisionModel`),
bound_reduction_pct (the mean reduction if every non-functional part were the straight TCP line: what no planner
can beat on these demonstrations),
success_rate (optimisations that returned a result) and planner_failures (non-functional parts where the planner
found no path in its budget, so the demonstrated part was kept and only TCP-shortcut).

bench_replan: Fig. 5 replans of the transport's tail of one optimised demonstration, towards random final goals:
the demonstrated hole turned about the carrier disk axis by up to ``max_turn`` (the hole circle), observed when the
TCP comes within ``observe_distance`` of the goal. ms_p50 / ms_p99 of the whole replan (IK, direct tails or ball
search, toppra, fine re-check; wall clock), cpu_ms_p50 / p99 the same in this process's CPU time (on a loaded
machine the better guide to the idle figure), plan_ms_p50 / p99 without the time parameterisation of a searched
path, success_rate over the goals whose pose is collision free, fallbacks (global planner or stop-and-go tail),
splice_vel_jump (largest |v_new - v_running| at the seam, rad/s), direct_tails (which direct tail was used),
ball_searches (replans where none was, so RRT-Connect / RRT* searched the ball), deformed_tails (the searched path
was not executable from the running velocity; the bent running tail was). "search": the same figures for a
subset of the goals replanned with the direct tails off (as when they are blocked).

Wall-clock times are figures only; the machine's load at the time is the caller's to report.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from nodes.planning.demos import DemoGenerator, DemoParams
from nodes.planning.local import LocalParams, LocalReplanner, goal_from_hole
from nodes.planning.optimize import OptimizeParams, optimize_demonstration
from nodes.planning.plan import PLANNERS, PlannerParams
from nodes.planning.scene import PlanningScene, SceneParams
from nodes.planning.segment import segment_demonstration
from nodes.planning.timing import time_parameterize
from schemas.geometry import make_T, rot_z
from sim.cell import build_cell


def _pct(x, q):
    return float(np.percentile(x, q)) if len(x) else float("nan")


def independent_recheck(scene: PlanningScene, demo, result, resolution: float = 0.003) -> bool:
    """Every planned (non-functional) part of ``result`` as executed (its time-parameterised knots, densified to
    ``resolution`` [m] of arm motion) is collision free by `CollisionModel.in_collision_batch` itself."""
    for seg, part in zip(result.segments, result.parts):
        if seg.functional:
            continue
        opening, held = (demo.opening_grasp, demo.held) if seg.holding else (demo.opening_free, None)
        tp = time_parameterize(part, scene.cell.joint_velocity_limit, scene.cell.joint_acceleration_limit)
        D = scene.densify(tp.positions, resolution)
        if np.any(scene.cm.in_collision_batch(D, opening, held)):
            return False
    return True


def _lower_bound(scene: PlanningScene, demo) -> float:
    """TCP length [m] if every non-functional part were the straight TCP line between its end points (no path
    can be shorter) and the functional parts as demonstrated."""
    X = scene.tcp_positions(demo.q)
    total = 0.0
    for s in segment_demonstration(demo, X):
        seg = X[s.start:s.end + 1]
        total += (float(np.sum(np.linalg.norm(np.diff(seg, axis=0), axis=1))) if s.functional
                  else float(np.linalg.norm(seg[-1] - seg[0])))
    return total


def bench_plan(demos: int = 5, seed: int = 0, planners: tuple[str, ...] = PLANNERS, check_budget: int = 1500,
               best_factor: int = 20, cell_seed: int = 0, tcp_shortcut: bool = True, fast_filter: bool = False) -> dict:
    """Optimise ``demos`` synthetic demonstrations with each planner (budget ``check_budget`` collision checks per
    non-functional part) and compare (module docstring). ``tcp_shortcut``: the TCP-space shortcutting after each
    planner (off: the planners' own paths, shortcut in joint space only). ``fast_filter``: `SceneParams.fast_filter`."""
    if isinstance(planners, str):  # from the command line: "rrtstar,rrtconnect"
        planners = tuple(p.strip() for p in planners.split(",") if p.strip())
    op = OptimizeParams() if tcp_shortcut else OptimizeParams(tcp_shortcut=None)
    cell = build_cell(seed=cell_seed)
    scene = PlanningScene(cell, SceneParams(fast_filter=fast_filter))
    gen = DemoGenerator(scene, DemoParams())
    rng = np.random.default_rng(seed)
    ds = [gen.generate(rng) for _ in range(demos)]
    per = {p: {"demo": [], "opt": [], "plan_s": [], "exec": [], "free": [], "fail": [], "planner_failures": 0}
           for p in planners}
    best = np.full(demos, np.inf)
    lower = [_lower_bound(scene, d) for d in ds]
    demo_len = [float(np.sum(np.linalg.norm(np.diff(scene.tcp_positions(d.q), axis=0), axis=1))) for d in ds]
    for i, d in enumerate(ds):
        for p in planners:
            pp = PlannerParams(planner=p, check_budget=check_budget)
            r = optimize_demonstration(scene, d, pp, seed=seed * 100 + i, params=op)
            if not r.success:
                per[p]["fail"].append(r.reason)
                continue
            per[p]["planner_failures"] += r.planner_failures
            per[p]["demo"].append(r.demo_tcp_length)
            per[p]["opt"].append(r.tcp_length)
            per[p]["plan_s"].append(r.planning_time_s)
            per[p]["exec"].append(r.exec_time_s)
            per[p]["free"].append(independent_recheck(scene, d, r))
            per[p].setdefault("idx", []).append(i)
            best[i] = min(best[i], r.tcp_length)
            if best_factor > 1:
                big = dataclasses.replace(pp, check_budget=check_budget * best_factor,
                                          time_budget_s=pp.time_budget_s * best_factor,
                                          simplify_time_s=pp.simplify_time_s * best_factor)
                rb = optimize_demonstration(scene, d, big, seed=seed * 100 + i + 50, params=op)
                if rb.success:
                    best[i] = min(best[i], rb.tcp_length)
    out = {"demos": demos, "seed": seed, "check_budget": check_budget, "best_factor": best_factor,
           "tcp_shortcut": tcp_shortcut, "lower_bound_len_m": float(np.mean(lower)),
           "bound_reduction_pct": float(np.mean([100 * (1 - lo / dl) for lo, dl in zip(lower, demo_len)])),
           "planners": {}}
    for p in planners:
        v = per[p]
        idx = np.array(v.get("idx", []), dtype=int)
        demo_l, opt_l = np.array(v["demo"]), np.array(v["opt"])
        out["planners"][p] = {
            "demo_len_m": float(demo_l.mean()) if len(demo_l) else float("nan"),
            "opt_len_m": float(opt_l.mean()) if len(opt_l) else float("nan"),
            "reduction_pct": float(np.mean(100 * (1 - opt_l / demo_l))) if len(opt_l) else float("nan"),
            "gap_to_best_pct": float(np.mean(100 * (opt_l / best[idx] - 1))) if len(opt_l) else float("nan"),
            "plan_s_p50": _pct(v["plan_s"], 50),
            "exec_time_s": float(np.mean(v["exec"])) if v["exec"] else float("nan"),
            "collision_free": float(np.mean(v["free"])) if v["free"] else 0.0,
            "success_rate": len(opt_l) / demos,
            "planner_failures": v["planner_failures"],
            "failures": v["fail"][:3],
        }
    return out


def bench_replan(trials: int = 50, seed: int = 0, max_turn: float = 0.4, observe_distance: tuple = (0.15, 0.35),
                 demos: int = 3, cell_seed: int = 0, params: LocalParams = LocalParams(),
                 fast_filter: bool = False, search_every: int = 4) -> dict:
    """Fig. 5 local replans towards ``trials`` random final goals (module docstring), spread over ``demos``
    optimised demonstrations; each trial observes the hole when the TCP is within a random distance in
    ``observe_distance`` [m] of the old goal and turns the hole about the disk axis by up to ``max_turn`` [rad].
    ``fast_filter``: `SceneParams.fast_filter` (the sphere filter before the exact checks). ``search_every``:
    every k-th feasible goal is replanned a second time with the direct tails off, as if they were blocked
    (Fig. 5's ball search, or the straight segment it tries first): its figures under "search" (0: not run)."""
    cell = build_cell(seed=cell_seed)
    scene = PlanningScene(cell, SceneParams(fast_filter=fast_filter))
    rng = np.random.default_rng(seed)
    gen = DemoGenerator(scene)
    cases = []
    for i in range(demos):
        d = gen.generate(rng)
        opt = optimize_demonstration(scene, d, PlannerParams(planner="rrtconnect"), seed=seed * 10 + i)
        if not opt.success:
            return {"error": f"no global plan: {opt.reason}"}
        k = [j for j, s in enumerate(opt.segments) if s.kind == "transport"][0]
        cases.append((d, opt.parts[k], opt.timed[k].hermite(0.0)))
    holes = cell.hole_poses()
    cx, cy = cell.params.machine.center_xy
    lr = LocalReplanner(scene, params)
    lr_search = LocalReplanner(scene, dataclasses.replace(params, direct=()))
    main, search = _ReplanStats(), _ReplanStats()
    infeasible = 0
    for n in range(trials):
        d, path, running = cases[n % len(cases)]
        scene.set_attachment(d.opening_grasp, d.held)
        T_goal_old = scene.kin.T_base_tcp(path[-1])
        T_hole = holes[int(np.argmin(np.linalg.norm(holes[:, :2, 3] - T_goal_old[:2, 3], axis=1)))]
        X = scene.tcp_positions(running.p)
        dist = rng.uniform(*observe_distance)
        t_obs = float(running.t[int(np.argmax(np.linalg.norm(X - T_goal_old[:3, 3], axis=1) < dist))])
        turn = rng.uniform(-max_turn, max_turn)
        c = np.array([cx, cy, 0.0])
        T_turn = make_T(rot_z(turn), c) @ make_T(None, -c)
        T_goal = goal_from_hole(T_hole, T_turn @ T_hole, T_goal_old)
        ik = scene.kin.ik(T_goal, path[-1])
        if not ik.success or not scene.valid(ik.q):
            infeasible += 1
            continue
        runs = [(lr, main)] + ([(lr_search, search)] if search_every and (n - infeasible) % search_every == 0 else [])
        for planner, stats in runs:
            planner.last_goal_tcp = None
            c0 = time.process_time()
            r = planner.replan(running, t_obs, T_goal, path[-1], seed=seed * 1000 + n)
            stats.add(r, running, (time.process_time() - c0) * 1e3)
    out = {"trials": trials, "seed": seed, "demos": demos, "feasible_goals": trials - infeasible}
    out.update(main.figures())
    out["lookahead_s"] = params.lookahead_s
    if search_every:
        out["search"] = search.figures()
    return out


class _ReplanStats:
    """Figures of a series of replans (`bench_replan`)."""

    def __init__(self):
        self.total, self.plan, self.cpu, self.jumps, self.reasons = [], [], [], [], []
        self.n = self.ok = self.fallbacks = self.ball_searches = self.deformed = 0
        self.kinds: dict[str, int] = {}

    def add(self, r, running, cpu_ms: float) -> None:
        self.n += 1
        self.cpu.append(cpu_ms)
        self.total.append(r.total_s * 1e3)
        self.plan.append(r.plan_s * 1e3)
        self.fallbacks += int(r.fallback) + int("timing_fallback" in r.info)
        direct = [x for x in r.info.get("searches", []) if x.startswith("skipped: ")]
        self.ball_searches += int(not direct)
        for x in direct:
            self.kinds[x] = self.kinds.get(x, 0) + 1
        self.deformed += int("deformed running tail" in r.info.get("rrtstar", ""))
        if r.success:
            self.ok += 1
            _, v_run, _ = running.evaluate(r.t_start)
            self.jumps.append(float(np.max(np.abs(r.tail.velocities[0] - v_run))))
        else:
            self.reasons.append(r.reason)

    def figures(self) -> dict:
        return {"replans": self.n, "ms_p50": _pct(self.total, 50), "ms_p99": _pct(self.total, 99),
                "cpu_ms_p50": _pct(self.cpu, 50), "cpu_ms_p99": _pct(self.cpu, 99),
                "plan_ms_p50": _pct(self.plan, 50), "plan_ms_p99": _pct(self.plan, 99),
                "success_rate": self.ok / self.n if self.n else float("nan"), "fallbacks": self.fallbacks,
                "splice_vel_jump": max(self.jumps) if self.jumps else float("nan"),
                "ball_searches": self.ball_searches, "deformed_tails": self.deformed,
                "direct_tails": {k.removeprefix("skipped: "): v for k, v in sorted(self.kinds.items())},
                "failures": self.reasons[:3]}


def bench_fastcheck(samples: int = 2000, seed: int = 0, cell_seed: int = 0, clearance: float = 0.0,
                    batch: int = 32) -> dict:
    """The conservative sphere filter (`nodes.planning.fastcheck`) against the exact `CollisionModel` on
    ``samples`` configurations per attachment (half uniform in the joint ranges, half around a synthetic
    demonstration): missed collisions (must be 0), the false-positive rate (exactly free states the filter
    cannot clear), the share of exactly free states it clears, and the cost per state [us] of both (figures only;
    the filter called on ``batch`` states at a time, about an edge's interpolation points)."""
    from nodes.planning.fastcheck import FastChecker
    from sim.collision import CollisionModel

    cell = build_cell(seed=cell_seed)
    cm = CollisionModel(cell)
    fc = FastChecker(cm)
    demo = DemoGenerator(PlanningScene(cell)).generate(np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    lo, hi = np.array(cell.joint_position_lower), np.array(cell.joint_position_upper)
    out = {"samples": samples, "seed": seed, "clearance_m": clearance, "batch": batch, "spheres": int(len(fc.robot_r)),
           "attachments": {}}
    for label, opening, held in (("free", demo.opening_free, None), ("holding", demo.opening_grasp, demo.held)):
        fc.set_attachment(opening, held)
        n = samples // 2
        Q = np.vstack([rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi), (n, 6)),
                       np.clip(demo.q[rng.integers(0, len(demo.q), samples - n)]
                               + rng.normal(0, 0.1, (samples - n, 6)), lo, hi)])
        t0 = time.perf_counter()
        parts = [fc.check(Q[a:a + batch], clearance=clearance) for a in range(0, len(Q), batch)]
        t_fast = time.perf_counter() - t0
        got = type(parts[0])(np.concatenate([g.cell_free for g in parts]), np.concatenate([g.voxel_free for g in parts]))
        t0 = time.perf_counter()
        exact = cm.in_collision_batch(Q, opening, held, clearance=clearance)
        t_exact = time.perf_counter() - t0
        free = ~exact
        out["attachments"][label] = {
            "exact_collision_rate": float(exact.mean()),
            "missed_collisions": int(np.sum(exact & got.cell_free)),
            "false_positive_rate": float(np.mean(~got.cell_free[free])) if free.any() else float("nan"),
            "cleared_free_rate": float(np.mean(got.cell_free[free])) if free.any() else float("nan"),
            "fast_us_per_state": t_fast / len(Q) * 1e6, "exact_us_per_state": t_exact / len(Q) * 1e6,
            "self_sphere_pairs": int(len(fc.pair_i)),
        }
    return out
